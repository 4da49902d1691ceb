//! `marl_eval.json`: an experiment's greedy evaluations in the raw-data layout of InstaDeep's
//! `marl-eval` (the aggregation and plotting tool JaxMARL, Mava and BenchMARL users feed), so a
//! Chorus experiment can be compared with theirs by the same statistics (IQM, probability of
//! improvement, sample-efficiency curves).
//!
//! Layout: `{env: {task: {algorithm: {run_SEED: {step_0: {step_count, metric: [..]}, …,
//! absolute_metrics: {metric: [..]}}}}}}`, the setting `ENV/PRESET` giving env and task. Key
//! order matters to `marl-eval` (it takes a run's last key as `absolute_metrics` and the steps in
//! the order they appear), so the maps are written in insertion order.
//!
//! What differs from `marl-eval`'s convention, said where a user reads the file: its metric
//! lists hold one value per evaluation episode, ours hold one value, the mean over the
//! evaluation's `run.eval_episodes` greedy episodes (`eval.csv` keeps no single episode), which
//! gives `marl-eval`'s per-step means unchanged; and `absolute_metrics` is the last evaluation,
//! not the best policy re-evaluated on ten times the episodes.

use serde::ser::{Serialize, SerializeMap, Serializer};

/// A JSON object written in insertion order.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Ordered<T>(pub Vec<(String, T)>);

impl<T: Serialize> Serialize for Ordered<T> {
    fn serialize<S: Serializer>(&self, s: S) -> Result<S::Ok, S::Error> {
        let mut m = s.serialize_map(Some(self.0.len()))?;
        for (k, v) in &self.0 {
            m.serialize_entry(k, v)?;
        }
        m.end()
    }
}

impl<T> Ordered<T> {
    /// The value under `key`, inserted (with `T::default()`) if absent.
    fn entry(&mut self, key: &str) -> &mut T
    where
        T: Default,
    {
        let i = match self.0.iter().position(|(k, _)| k == key) {
            Some(i) => i,
            None => {
                self.0.push((key.to_string(), T::default()));
                self.0.len() - 1
            }
        };
        &mut self.0[i].1
    }
}

/// One run: `step_i` objects, then `absolute_metrics`.
pub type Run = Ordered<Ordered<serde_json::Value>>;
/// The whole file: env → task → algorithm → run.
pub type MarlEval = Ordered<Ordered<Ordered<Ordered<Run>>>>;

/// A run's evaluations from its `eval.csv` text: `episode_return` (the `return_mean` column) and
/// `success_rate`. `None` without evaluations. (`message_accuracy` stays out: `marl-eval` reads
/// the metric names of its first algorithm's run and expects them in every other one, and only
/// the language variants have it; `summary.json` has it.)
pub fn run_from_eval_csv(text: &str) -> Option<Run> {
    let mut lines = text.lines();
    let header: Vec<&str> = lines.next()?.split(',').collect();
    let col = |name: &str| header.iter().position(|h| *h == name);
    let (step, ret, succ) = (col("step")?, col("return_mean")?, col("success_rate")?);
    let rows: Vec<Vec<f64>> = lines
        .filter(|l| !l.trim().is_empty())
        .map(|l| {
            l.split(',')
                .map(|v| v.parse().unwrap_or(f64::NAN))
                .collect()
        })
        .filter(|r: &Vec<f64>| r.len() == header.len() && r[step].is_finite())
        .collect();
    if rows.is_empty() {
        return None;
    }
    let metrics = |r: &[f64]| {
        Ordered(vec![
            ("episode_return".to_string(), serde_json::json!([r[ret]])),
            ("success_rate".to_string(), serde_json::json!([r[succ]])),
        ])
    };
    let mut run = Ordered(Vec::with_capacity(rows.len() + 1));
    for (i, r) in rows.iter().enumerate() {
        let mut m = Ordered(vec![(
            "step_count".to_string(),
            serde_json::json!(r[step] as u64),
        )]);
        m.0.extend(metrics(r).0);
        run.0.push((format!("step_{i}"), m));
    }
    let last = rows.last().expect("non-empty");
    run.0.push(("absolute_metrics".to_string(), metrics(last)));
    Some(run)
}

/// Adds one run (its setting `ENV/PRESET`, algorithm, seed and `eval.csv` text) under
/// `env → task → algorithm → run_SEED`; a run without evaluations is left out. `summarise`
/// calls it for the finished runs it puts in `summary.json`, so both files hold the same runs.
pub fn add_run(out: &mut MarlEval, setting: &str, algorithm: &str, seed: u64, eval_csv: &str) {
    let Some(run) = run_from_eval_csv(eval_csv) else {
        return;
    };
    let (env, task) = setting.split_once('/').unwrap_or((setting, "default"));
    *out.entry(env)
        .entry(task)
        .entry(algorithm)
        .entry(&format!("run_{seed}")) = run;
}
