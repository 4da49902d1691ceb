//! `marl_eval.json` follows marl-eval's raw-data layout, in the key order marl-eval relies on.

use chorus_exp::experiment::Job;
use chorus_exp::marl_eval::{from_jobs, run_from_eval_csv};

fn eval_csv(rows: usize, lang: bool) -> String {
    let mut s = String::from(if lang {
        "step,return_mean,return_std,success_rate,message_accuracy\n"
    } else {
        "step,return_mean,return_std,success_rate\n"
    });
    for i in 0..rows {
        let step = (i + 1) * 1000;
        s.push_str(&format!(
            "{step},{},0.5,{}",
            i as f64 - 3.25,
            i as f64 / 20.0
        ));
        if lang {
            s.push_str(",0.9");
        }
        s.push('\n');
    }
    s
}

#[test]
fn a_run_lists_its_evaluations_in_order_then_the_last_as_absolute() {
    let run = run_from_eval_csv(&eval_csv(12, true)).unwrap();
    let keys: Vec<&str> = run.0.iter().map(|(k, _)| k.as_str()).collect();
    let want: Vec<String> = (0..12)
        .map(|i| format!("step_{i}"))
        .chain(["absolute_metrics".to_string()])
        .collect();
    assert_eq!(keys, want);
    let v: serde_json::Value = serde_json::to_value(&run).unwrap();
    assert_eq!(v["step_10"]["step_count"], 11000);
    assert_eq!(v["step_10"]["episode_return"], serde_json::json!([6.75]));
    assert_eq!(v["step_10"]["success_rate"], serde_json::json!([0.5]));
    // message accuracy stays out: marl-eval wants the same metrics in every algorithm's runs
    assert!(v["step_10"].get("message_accuracy").is_none());
    assert_eq!(
        v["absolute_metrics"],
        serde_json::json!({"episode_return": [7.75], "success_rate": [0.55]})
    );
    // written in that order, not sorted (`step_10` would come before `step_2`)
    let text = serde_json::to_string(&run).unwrap();
    let pos = |k: &str| text.find(&format!("\"{k}\"")).unwrap();
    assert!(pos("step_2") < pos("step_10") && pos("step_11") < pos("absolute_metrics"));
    assert!(run_from_eval_csv("step,return_mean,return_std,success_rate\n").is_none());
    assert!(run_from_eval_csv("").is_none());
}

#[test]
fn jobs_nest_by_env_task_algorithm_and_seed() {
    let d = std::env::temp_dir().join(format!("chorus-marl-eval-{}", std::process::id()));
    let mut jobs = Vec::new();
    for alg in ["qmix", "qmix+jim"] {
        for seed in [3, 4] {
            let dir = d.join(format!("{alg}-{seed}"));
            std::fs::create_dir_all(&dir).unwrap();
            std::fs::write(dir.join("eval.csv"), eval_csv(2, false)).unwrap();
            jobs.push(Job {
                algorithm: alg.into(),
                setting: "climbing_grid/2a-c50".into(),
                seed,
                dir,
                sets: Vec::new(),
            });
        }
    }
    // a job whose run never wrote an evaluation is left out
    jobs.push(Job {
        algorithm: "qmix".into(),
        setting: "climbing_grid/2a-c50".into(),
        seed: 5,
        dir: d.join("missing"),
        sets: Vec::new(),
    });
    let v = serde_json::to_value(from_jobs(&jobs)).unwrap();
    let task = &v["climbing_grid"]["2a-c50"];
    assert_eq!(task.as_object().unwrap().len(), 2);
    for alg in ["qmix", "qmix+jim"] {
        let runs = task[alg].as_object().unwrap();
        let names: Vec<&String> = runs.keys().collect();
        assert_eq!(names, ["run_3", "run_4"]);
        assert_eq!(task[alg]["run_4"]["step_1"]["step_count"], 2000);
    }
    std::fs::remove_dir_all(&d).ok();
}
