//! `marl_eval.json` follows marl-eval's raw-data layout, in the key order marl-eval relies on.

use chorus_exp::marl_eval::{add_run, run_from_eval_csv, MarlEval};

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
fn runs_nest_by_env_task_algorithm_and_seed() {
    let mut m = MarlEval::default();
    for alg in ["qmix", "qmix+jim"] {
        for seed in [3, 4] {
            add_run(
                &mut m,
                "climbing_grid/2a-c50",
                alg,
                seed,
                &eval_csv(2, false),
            );
        }
    }
    // a run that never wrote an evaluation is left out
    add_run(&mut m, "climbing_grid/2a-c50", "qmix", 5, "");
    let v = serde_json::to_value(&m).unwrap();
    let task = &v["climbing_grid"]["2a-c50"];
    assert_eq!(task.as_object().unwrap().len(), 2);
    for alg in ["qmix", "qmix+jim"] {
        let runs = task[alg].as_object().unwrap();
        let names: Vec<&String> = runs.keys().collect();
        assert_eq!(names, ["run_3", "run_4"]);
        assert_eq!(task[alg]["run_4"]["step_1"]["step_count"], 2000);
    }
}
