//! Run configs: one TOML file per run (see `configs/`), validated on load. Every table has
//! documented defaults; an unknown or mistyped key is an error naming the key and the file.
//! `--set key.path=value` overrides any key (the value is read as TOML, else as a string).

use std::path::Path;

use chorus_learn::comm::language::LanguageConfig;
use chorus_learn::intrinsic::jim::{IntrinsicAlgo, IntrinsicMode};
use chorus_learn::intrinsic::NoveltyConfig;
use chorus_learn::onpolicy::{IntrinsicSetup, OnPolicySetup};
use chorus_learn::ppo::mappo::Comm;
use chorus_learn::ppo::MappoConfig;
use chorus_learn::value::{Mixing, QmixConfig, ValueConfig};
use chorus_learn::OffPolicySetup;
use serde::{Deserialize, Serialize};

/// Errors of loading a config.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    /// The file cannot be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// The path.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// The TOML is malformed or does not fit the schema.
    #[error("{origin}: {msg}")]
    Invalid {
        /// File (and `--set` key) the error comes from.
        origin: String,
        /// What is wrong, naming the key.
        msg: String,
    },
    /// A `--set` argument is not `key.path=value`.
    #[error("--set {0}: expected key.path=value")]
    BadSet(String),
}

/// `[env]`: which environment.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnvConfig {
    /// Registry name (`chorus env list`).
    pub name: String,
    /// Preset (default: the environment's default preset).
    #[serde(default)]
    pub preset: Option<String>,
    /// Overrides of the environment's own configuration (a table; unknown keys are errors).
    #[serde(default)]
    pub config: Option<toml::Table>,
}

/// The learner of a run (`algo.name`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LearnerName {
    /// Independent Q-learners (`[value]`).
    Iql,
    /// VDN (`[value]`).
    Vdn,
    /// QMIX (`[value]`, `[qmix]`).
    Qmix,
    /// MAPPO (`[mappo]`).
    Mappo,
}

impl LearnerName {
    /// The config name.
    pub fn name(self) -> &'static str {
        match self {
            LearnerName::Iql => "iql",
            LearnerName::Vdn => "vdn",
            LearnerName::Qmix => "qmix",
            LearnerName::Mappo => "mappo",
        }
    }

    /// The value factorisation of a value-based learner (`None` for MAPPO).
    pub fn mixing(self) -> Option<Mixing> {
        match self {
            LearnerName::Iql => Some(Mixing::Iql),
            LearnerName::Vdn => Some(Mixing::Vdn),
            LearnerName::Qmix => Some(Mixing::Qmix),
            LearnerName::Mappo => None,
        }
    }
}

/// `[algo]`: which learner and which intrinsic reward.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AlgoConfig {
    /// `qmix`, `vdn`, `iql` or `mappo` (`qmix`).
    pub name: LearnerName,
    /// MAPPO's communication (thesis Table 5.1): `none` (plain MAPPO), `no-comm`, `language`,
    /// `oracle`, `emergent-continuous`, `observations`, `no-comm+language`,
    /// `oracle+no-language`, `emergent-discrete` (`none`).
    pub comm: Comm,
    /// `none`, `rnd`, `noveld`, `e3b` or `e2s-noveld` (`none`).
    pub intrinsic: IntrinsicAlgo,
    /// `joint` (JIM), `local` (LIM), `llec` (JIM-LLEC) or `eec` (JIM-EEC) (`joint`).
    pub intrinsic_mode: IntrinsicMode,
    /// Weight β of the intrinsic reward, `r = r_ext + β r_int` (thesis §4.4; 0.1, the code's
    /// default; the per-task configs set the scripts' values).
    pub beta: f64,
    /// Frames after which the oracle stops (Language (Frozen-K), thesis §5.5.2; 0 = never,
    /// the default): the ε-oracle decays within them, then the agents hear only generated
    /// messages; the language losses stop and the language learner freezes, unless a language
    /// dataset (`language.dataset_size`) keeps training them.
    pub language_stop_after: u64,
}

impl Default for AlgoConfig {
    fn default() -> Self {
        AlgoConfig {
            name: LearnerName::Qmix,
            comm: Comm::None,
            intrinsic: IntrinsicAlgo::None,
            intrinsic_mode: IntrinsicMode::Joint,
            beta: 0.1,
            language_stop_after: 0,
        }
    }
}

/// `[run]`: budget, seed and bookkeeping.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RunConfig {
    /// Training frames (environment steps) (1 000 000).
    pub frames: u64,
    /// Seed of everything random in the run (1).
    pub seed: u64,
    /// Frames between greedy evaluations (100 000, the authors').
    pub eval_every: u64,
    /// Greedy episodes per evaluation (10; the authors ran 1).
    pub eval_episodes: usize,
    /// Frames between checkpoints (0: only at the end) (500 000).
    pub checkpoint_every: u64,
    /// What counts as success: `auto` (the task's optimum: the climbing game's spike, i.e. a
    /// positive return; the matrix games' best payoff; all preys caught; the box in a corner;
    /// both agents on orange landmarks), `positive_return`, `terminated`, `reward_at_least:X`
    /// (some step's team reward ≥ X) or `none`.
    pub success: String,
    /// A run folder whose trained networks start this run (empty: fresh networks, the
    /// default). Fine-tuning, as the thesis' transfer of 9×9 Predator-Prey agents to 15×15
    /// (§5.5.2, Fig. 5.6–5.7): every network parameter (agents, mixer and target networks;
    /// MAPPO's actors, critics, communication and language modules, and its value-normaliser
    /// statistics) is copied from that run's last checkpoint; optimisers, replay, intrinsic
    /// modules, frame counts and the ε / ε-oracle schedules start afresh. The source must
    /// use the same learner, communication variant, network sizes and observation and action
    /// sizes (a mismatch names the first differing tensor). A relative path is taken from the
    /// current directory.
    pub init_from: String,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            frames: 1_000_000,
            seed: 1,
            eval_every: 100_000,
            eval_episodes: 10,
            checkpoint_every: 500_000,
            success: "auto".into(),
            init_from: String::new(),
        }
    }
}

/// A whole run config.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Config {
    /// What the config reproduces (free text, e.g. "thesis §4.7.1, Fig. 4.5").
    #[serde(default)]
    pub description: String,
    /// The environment.
    pub env: EnvConfig,
    /// The learner and intrinsic reward.
    #[serde(default)]
    pub algo: AlgoConfig,
    /// Budget and bookkeeping.
    #[serde(default)]
    pub run: RunConfig,
    /// IQL/VDN/QMIX settings.
    #[serde(default)]
    pub value: ValueConfig,
    /// QMIX mixer settings.
    #[serde(default)]
    pub qmix: QmixConfig,
    /// `algo.intrinsic = "rnd"` settings.
    #[serde(default)]
    pub rnd: NoveltyConfig,
    /// `algo.intrinsic = "noveld"` settings.
    #[serde(default)]
    pub noveld: NoveltyConfig,
    /// `algo.intrinsic = "e3b"` settings.
    #[serde(default)]
    pub e3b: NoveltyConfig,
    /// `algo.intrinsic = "e2s-noveld"` settings (JIM, LIM and the ablations).
    #[serde(default)]
    pub e2s_noveld: NoveltyConfig,
    /// `algo.name = "mappo"` settings.
    #[serde(default)]
    pub mappo: MappoConfig,
    /// The language learner of the language variants (`algo.comm = "language"`, …).
    #[serde(default)]
    pub language: LanguageConfig,
}

/// How success of an episode is judged.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Success {
    /// Never (tasks without an optimum to reach, e.g. simple_spread).
    Never,
    /// The episode's extrinsic return is positive.
    PositiveReturn,
    /// The episode ended in a terminal state.
    Terminated,
    /// Some step's team reward reached this value.
    RewardAtLeast(f32),
}

impl Success {
    /// Whether an episode counts as a success.
    pub fn judge(self, st: &chorus_learn::EpisodeStats) -> bool {
        match self {
            Success::Never => false,
            Success::PositiveReturn => st.return_ext > 0.0,
            Success::Terminated => st.terminated,
            Success::RewardAtLeast(x) => st.max_reward >= x - 1e-5,
        }
    }
}

fn set_path(root: &mut toml::Table, path: &str, value: toml::Value) -> Result<(), String> {
    let parts: Vec<&str> = path.split('.').collect();
    let mut t = root;
    for (k, part) in parts.iter().enumerate() {
        if part.is_empty() {
            return Err(format!("empty component in key `{path}`"));
        }
        if k + 1 == parts.len() {
            t.insert(part.to_string(), value);
            return Ok(());
        }
        let entry = t
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()));
        t = match entry {
            toml::Value::Table(tt) => tt,
            _ => return Err(format!("`{}` is not a table", parts[..=k].join("."))),
        };
    }
    Ok(())
}

/// Most greedy episodes per evaluation (`run.eval_episodes`, `chorus eval --episodes`): far
/// above any use, low enough that the per-episode buffers can always be allocated.
pub const MAX_EVAL_EPISODES: usize = 1 << 20;

/// The dotted key of the first non-finite float in `t` (TOML allows `nan` and `inf`; JSON,
/// which the environments read their overrides from, cannot hold them).
fn check_finite(t: &toml::Table, prefix: &str) -> Result<(), String> {
    fn walk(v: &toml::Value, key: &str) -> Result<(), String> {
        match v {
            toml::Value::Float(f) if !f.is_finite() => Err(key.to_string()),
            toml::Value::Table(t) => t
                .iter()
                .try_for_each(|(k, v)| walk(v, &format!("{key}.{k}"))),
            toml::Value::Array(a) => a
                .iter()
                .enumerate()
                .try_for_each(|(i, v)| walk(v, &format!("{key}[{i}]"))),
            _ => Ok(()),
        }
    }
    t.iter()
        .try_for_each(|(k, v)| walk(v, &format!("{prefix}.{k}")))
}

/// A TOML error of `text` as one line: the message, led by the line number and that line's
/// text when the error has a position (run configs and experiment files report it alike).
pub fn toml_error_at(text: &str, e: &toml::de::Error) -> String {
    let mut msg = e.message().trim().to_string();
    if msg.is_empty() {
        msg = "malformed TOML (a line ending in a bare carriage return?)".into();
    }
    if let Some(span) = e.span() {
        let before = &text[..span.start.min(text.len())];
        let line = before.matches('\n').count() + 1;
        let content = text.lines().nth(line - 1).unwrap_or("").trim();
        msg = format!("line {line} (`{content}`): {msg}");
    }
    msg
}

/// Parses one `key.path=value` override; the value is TOML (`7e-4`, `true`, `"x"`, `[1, 2]`)
/// or, failing that, a bare string (`qmix`).
pub fn parse_set(s: &str) -> Result<(String, toml::Value), ConfigError> {
    let (k, v) = s
        .split_once('=')
        .ok_or_else(|| ConfigError::BadSet(s.into()))?;
    let (k, v) = (k.trim(), v.trim());
    if k.is_empty() {
        return Err(ConfigError::BadSet(s.into()));
    }
    let value = match format!("v = {v}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(v.into())),
        // A number TOML cannot hold (an integer past i64, a float past f64) would otherwise
        // become a string and be reported as a wrong type.
        Err(_)
            if v.trim_start_matches(['+', '-'])
                .starts_with(|c: char| c.is_ascii_digit())
                && v.parse::<f64>().is_ok() =>
        {
            return Err(ConfigError::Invalid {
                origin: format!("--set {k}"),
                msg: format!(
                    "`{v}` is out of range (integers up to {}, finite floats)",
                    i64::MAX
                ),
            })
        }
        Err(_) => toml::Value::String(v.into()),
    };
    Ok((k.to_string(), value))
}

/// Deserialises `table` (unknown keys and wrong types are errors); `validate` is separate, since
/// a combination of settings is judged only once every `--set` is applied.
fn from_table(table: toml::Table, origin: &str) -> Result<Config, ConfigError> {
    toml::Value::Table(table)
        .try_into()
        .map_err(|e: toml::de::Error| ConfigError::Invalid {
            origin: origin.into(),
            msg: e.message().trim().to_string(),
        })
}

impl Config {
    /// Reads `path`, applies `sets` (`key.path=value`), validates.
    pub fn load(path: &Path, sets: &[String]) -> Result<Config, ConfigError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read {
            path: path.display().to_string(),
            source,
        })?;
        Self::parse(&text, &path.display().to_string(), sets)
    }

    /// Parses TOML `text` (from `origin`, for messages) with `sets` applied.
    pub fn parse(text: &str, origin: &str, sets: &[String]) -> Result<Config, ConfigError> {
        let located = |e: toml::de::Error| ConfigError::Invalid {
            origin: origin.into(),
            msg: toml_error_at(text, &e),
        };
        let mut merged: toml::Table = text.parse().map_err(located)?;
        if merged.contains_key("experiment") {
            return Err(ConfigError::Invalid {
                origin: origin.into(),
                msg: "an experiment file (it has [experiment]), not a run config: run it with `chorus experiment`".into(),
            });
        }
        // Deserialise the text itself first: its errors carry the line of the offending key,
        // and an error is blamed on the file before any --set is applied.
        let direct: Config = toml::from_str(text).map_err(located)?;
        if sets.is_empty() {
            direct.validate(origin)?;
            return Ok(direct);
        }
        let mut cfg = direct;
        let mut keys = Vec::with_capacity(sets.len());
        for s in sets {
            let (k, v) = parse_set(s)?;
            set_path(&mut merged, &k, v).map_err(|msg| ConfigError::Invalid {
                origin: format!("--set {k}"),
                msg,
            })?;
            // deserialised after each --set, so an unknown key or a wrong type names the one
            // that brought it
            cfg = from_table(merged.clone(), &format!("{origin} with --set {k}"))?;
            keys.push(k);
        }
        // The combination is checked once all are applied: `--set algo.name=qmix --set
        // algo.comm=none` on a Language config is valid although its first half alone is not.
        cfg.validate(&format!("{origin} with --set {}", keys.join(", --set ")))?;
        Ok(cfg)
    }

    /// Range checks that serde cannot express.
    pub fn validate(&self, origin: &str) -> Result<(), ConfigError> {
        let bad = |key: &str, why: &str| ConfigError::Invalid {
            origin: origin.into(),
            msg: format!("`{key}` {why}"),
        };
        if self.run.frames == 0 {
            return Err(bad("run.frames", "must be at least 1"));
        }
        if self.run.eval_every == 0 {
            return Err(bad("run.eval_every", "must be at least 1"));
        }
        if self.run.eval_episodes == 0 {
            return Err(bad("run.eval_episodes", "must be at least 1"));
        }
        if self.run.eval_episodes > MAX_EVAL_EPISODES {
            return Err(bad(
                "run.eval_episodes",
                &format!("= {}: at most {MAX_EVAL_EPISODES}", self.run.eval_episodes),
            ));
        }
        if let Some(t) = &self.env.config {
            check_finite(t, "env.config").map_err(|k| bad(&k, "must be a finite number"))?;
        }
        self.success_rule_keyed().map_err(|(key, m)| bad(key, &m))?;
        self.value
            .validate("value")
            .map_err(|e| ConfigError::Invalid {
                origin: origin.into(),
                msg: e.to_string(),
            })?;
        self.novelty()
            .validate(self.novelty_table())
            .map_err(|e| ConfigError::Invalid {
                origin: origin.into(),
                msg: e.to_string(),
            })?;
        if matches!(
            self.algo.intrinsic_mode,
            IntrinsicMode::Llec | IntrinsicMode::Eec
        ) && self.algo.intrinsic != IntrinsicAlgo::E2sNoveld
        {
            return Err(bad(
                "algo.intrinsic_mode",
                "`llec` and `eec` are ablations of `algo.intrinsic = \"e2s-noveld\"`",
            ));
        }
        if self.algo.name == LearnerName::Qmix {
            self.qmix.validate().map_err(|e| ConfigError::Invalid {
                origin: origin.into(),
                msg: e.to_string(),
            })?;
        }
        if !(self.algo.beta >= 0.0 && self.algo.beta.is_finite()) {
            return Err(bad("algo.beta", "must be a non-negative number"));
        }
        if self.algo.name == LearnerName::Mappo {
            if self.algo.language_stop_after > 0 && self.algo.comm != Comm::Language {
                return Err(bad(
                    "algo.language_stop_after",
                    "stops the oracle of `algo.comm = \"language\"` (Frozen-K); other variants have none to stop",
                ));
            }
            if self.language.dataset_size > 0 && !self.algo.comm.language_losses() {
                return Err(bad(
                    "language.dataset_size",
                    "keeps examples for the language losses, which this `algo.comm` does not train",
                ));
            }
            self.mappo.validate().map_err(|e| ConfigError::Invalid {
                origin: origin.into(),
                msg: e.to_string(),
            })?;
            if let Err(m) = self.language.validate() {
                return Err(ConfigError::Invalid {
                    origin: origin.into(),
                    msg: format!("`language`: {m}"),
                });
            }
        } else if self.algo.comm != Comm::None {
            return Err(bad("algo.comm", "needs `algo.name = \"mappo\"`"));
        } else if self.algo.language_stop_after > 0 {
            return Err(bad(
                "algo.language_stop_after",
                "needs `algo.name = \"mappo\"` and `algo.comm = \"language\"`",
            ));
        }
        Ok(())
    }

    /// The table holding the active intrinsic module's settings.
    pub fn novelty_table(&self) -> &'static str {
        match self.algo.intrinsic {
            IntrinsicAlgo::Rnd => "rnd",
            IntrinsicAlgo::Noveld => "noveld",
            IntrinsicAlgo::E3b => "e3b",
            IntrinsicAlgo::None | IntrinsicAlgo::E2sNoveld => "e2s_noveld",
        }
    }

    /// The active intrinsic module's settings.
    pub fn novelty(&self) -> &NoveltyConfig {
        match self.algo.intrinsic {
            IntrinsicAlgo::Rnd => &self.rnd,
            IntrinsicAlgo::Noveld => &self.noveld,
            IntrinsicAlgo::E3b => &self.e3b,
            IntrinsicAlgo::None | IntrinsicAlgo::E2sNoveld => &self.e2s_noveld,
        }
    }

    /// The algorithm's display name as in the thesis' figures: `qmix`, `qmix+jim`, `qmix+lim`,
    /// `qmix+jim-llec`, `qmix+jim-eec`, `vdn+rnd`, `iql+noveld-local`, …
    pub fn algorithm_name(&self) -> String {
        let base = match (self.algo.name, self.algo.comm) {
            (LearnerName::Mappo, Comm::None) => "mappo",
            (LearnerName::Mappo, c) => c.name(),
            (l, _) => l.name(),
        };
        let mode = self.algo.intrinsic_mode;
        match self.algo.intrinsic {
            IntrinsicAlgo::None => base.to_string(),
            IntrinsicAlgo::E2sNoveld => match mode {
                IntrinsicMode::Joint => format!("{base}+jim"),
                IntrinsicMode::Local => format!("{base}+lim"),
                IntrinsicMode::Llec => format!("{base}+jim-llec"),
                IntrinsicMode::Eec => format!("{base}+jim-eec"),
            },
            other => match mode {
                IntrinsicMode::Local => format!("{base}+{}-local", other.name()),
                _ => format!("{base}+{}", other.name()),
            },
        }
    }

    /// The success rule for this task.
    pub fn success_rule(&self) -> Result<Success, String> {
        self.success_rule_keyed().map_err(|(_, m)| m)
    }

    /// [`Config::success_rule`], with the key the error comes from: `auto` reads the reward
    /// bounds of the matrix games from the environment, so a bad `env.preset` or `env.config`
    /// shows up here and must be blamed on `env`, not on `run.success`.
    fn success_rule_keyed(&self) -> Result<Success, (&'static str, String)> {
        let s = self.run.success.as_str();
        let rule = |m: String| ("run.success", m);
        Ok(match s {
            "none" => Success::Never,
            "positive_return" => Success::PositiveReturn,
            "terminated" => Success::Terminated,
            "auto" => match self.env.name.as_str() {
                "climbing_grid" => Success::PositiveReturn,
                "climbing_matrix" | "penalty" => {
                    let overrides = self.env_overrides();
                    let b = chorus_zoo::reward_bounds(
                        &self.env.name,
                        self.env.preset.as_deref(),
                        overrides.as_ref(),
                    )
                    .map_err(|e| ("env.preset` or `env.config", format!("is wrong: {e}")))?;
                    Success::RewardAtLeast(b.hi)
                }
                "predator_prey" | "box_pushing" => Success::Terminated,
                "coordinated_placement" => Success::RewardAtLeast(10.0),
                _ => Success::Never,
            },
            other => match other.strip_prefix("reward_at_least:") {
                Some(x) => match x.trim().parse::<f32>() {
                    Ok(v) if v.is_finite() => Success::RewardAtLeast(v),
                    _ => {
                        return Err(rule(format!(
                            "`{other}`: the threshold is not a finite number"
                        )))
                    }
                },
                None => {
                    return Err(rule(format!(
                        "unknown rule `{other}` (auto, positive_return, terminated, reward_at_least:X, none)"
                    )))
                }
            },
        })
    }

    /// The environment overrides as JSON (what `chorus_zoo::make_with` takes).
    pub fn env_overrides(&self) -> Option<serde_json::Value> {
        self.env
            .config
            .as_ref()
            .map(|t| serde_json::to_value(t).expect("TOML tables convert to JSON"))
    }

    /// The learner setup.
    /// The on-policy setup (MAPPO).
    pub fn on_policy_setup(&self) -> OnPolicySetup {
        OnPolicySetup {
            mappo: self.mappo.clone(),
            comm: self.algo.comm,
            language: self.language.clone(),
            frames: self.run.frames,
            seed: self.run.seed,
            language_stop_after: self.algo.language_stop_after,
            intrinsic: IntrinsicSetup {
                algo: self.algo.intrinsic,
                mode: self.algo.intrinsic_mode,
                novelty: self.novelty().clone(),
                beta: self.algo.beta,
            },
        }
    }

    /// The off-policy setup (`algo.name` must be a value-based learner).
    pub fn setup(&self) -> OffPolicySetup {
        OffPolicySetup {
            mixing: self.algo.name.mixing().unwrap_or(Mixing::Qmix),
            value: self.value.clone(),
            qmix: self.qmix.clone(),
            intrinsic: self.algo.intrinsic,
            intrinsic_mode: self.algo.intrinsic_mode,
            novelty: self.novelty().clone(),
            beta: self.algo.beta,
            frames: self.run.frames,
            seed: self.run.seed,
        }
    }
}
