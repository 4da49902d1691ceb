//! The training workflow through the built binary: config errors, run folders, resume after a
//! `kill -9` with CSVs identical to an uninterrupted run, eval/render, NaN stops, experiments.

use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

fn chorus(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_chorus"))
        .args(args)
        .output()
        .expect("running chorus")
}

fn ok(args: &[&str]) -> String {
    let o = chorus(args);
    assert!(
        o.status.success(),
        "chorus {args:?} failed: {}",
        String::from_utf8_lossy(&o.stderr)
    );
    String::from_utf8(o.stdout).unwrap()
}

/// A clean failure: exit 1, no panic; returns stderr's last line (the error).
fn fails(args: &[&str]) -> String {
    let o = chorus(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "chorus {args:?} should fail");
    assert_eq!(o.status.code(), Some(1), "chorus {args:?}: {err}");
    assert!(!err.contains("panicked"), "chorus {args:?} panicked: {err}");
    let last = err.trim_end().lines().last().unwrap_or("").to_string();
    assert!(last.starts_with("error: "), "{err}");
    last
}

fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("chorus-train-test-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn repo_config(name: &str) -> String {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name)
        .display()
        .to_string()
}

/// A small, fast climbing run: QMIX + JIM, 8-episode batches, small networks.
const SMALL: &[&str] = &[
    "--set",
    "run.eval_every=1000",
    "--set",
    "run.eval_episodes=3",
    "--set",
    "value.batch_size=8",
    "--set",
    "value.buffer_size=100",
    "--set",
    "value.hidden=32",
    "--set",
    "e2s_noveld.hidden=32",
    "--set",
    "e2s_noveld.embed=16",
    "--quiet",
];

fn train_args<'a>(cfg: &'a str, out: &'a str, extra: &[&'a str]) -> Vec<&'a str> {
    let mut v = vec!["train", cfg, "--out", out];
    v.extend_from_slice(SMALL);
    v.extend_from_slice(extra);
    v
}

fn read(p: &Path) -> String {
    std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn bad_configs_name_the_key_and_the_file() {
    let d = scratch("bad");
    let cfg = repo_config("climbing.toml");
    let typo = d.join("typo.toml");
    std::fs::write(
        &typo,
        "[env]\nname = \"climbing_grid\"\n[value]\nlrr = 1e-3\n",
    )
    .unwrap();
    let e = fails(&[
        "train",
        typo.to_str().unwrap(),
        "--out",
        d.join("r").to_str().unwrap(),
    ]);
    assert!(e.contains("lrr") && e.contains("typo.toml"), "{e}");
    let table = d.join("table.toml");
    std::fs::write(
        &table,
        "[env]\nname = \"climbing_grid\"\n[valu]\nlr = 1e-3\n",
    )
    .unwrap();
    let e = fails(&["train", table.to_str().unwrap()]);
    assert!(e.contains("valu") && e.contains("table.toml"), "{e}");
    let ty = d.join("type.toml");
    std::fs::write(
        &ty,
        "[env]\nname = \"climbing_grid\"\n[run]\nframes = \"many\"\n",
    )
    .unwrap();
    let e = fails(&["train", ty.to_str().unwrap()]);
    assert!(e.contains("type.toml") && e.contains("frames"), "{e}");
    let e = fails(&["train", &cfg, "--set", "algo.name=qmox"]);
    assert!(e.contains("qmox") && e.contains("algo.name"), "{e}");
    let e = fails(&["train", &cfg, "--set", "value.hiddn=3"]);
    assert!(
        e.contains("hiddn") && e.contains("--set value.hiddn"),
        "{e}"
    );
    let e = fails(&["train", &cfg, "--set", "noequals"]);
    assert!(e.contains("noequals"), "{e}");
    let e = fails(&[
        "train",
        &cfg,
        "--set",
        "algo.intrinsic=rnd",
        "--set",
        "algo.intrinsic_mode=eec",
    ]);
    assert!(e.contains("algo.intrinsic_mode"), "{e}");
    let e = fails(&["train", &cfg, "--set", "value.gamma=2"]);
    assert!(e.contains("value.gamma"), "{e}");
    let e = fails(&["train", &cfg, "--set", "env.name=nope"]);
    assert!(e.contains("nope"), "{e}");
    let e = fails(&["train", d.join("missing.toml").to_str().unwrap()]);
    assert!(e.contains("missing.toml"), "{e}");
    let e = fails(&["train", "--resume", d.to_str().unwrap()]);
    assert!(e.contains("run.json"), "{e}");
    let e = fails(&["eval", d.to_str().unwrap()]);
    assert!(e.contains("run.json"), "{e}");
}

#[test]
fn resume_after_kill_gives_identical_csvs() {
    let d = scratch("kill");
    let cfg = repo_config("climbing.toml");
    let frames = [
        "--set",
        "run.frames=12000",
        "--set",
        "run.checkpoint_every=1600",
    ];
    let full = d.join("full");
    ok(&train_args(&cfg, full.to_str().unwrap(), &frames));
    // the same run, killed with SIGKILL soon after its first checkpoint
    let killed = d.join("killed");
    let mut child = Command::new(env!("CARGO_BIN_EXE_chorus"))
        .args(train_args(&cfg, killed.to_str().unwrap(), &frames))
        .stdout(Stdio::null())
        .stderr(Stdio::null())
        .spawn()
        .unwrap();
    let t0 = Instant::now();
    while !killed.join("checkpoint.bin").exists() {
        assert!(
            t0.elapsed() < Duration::from_secs(120),
            "no checkpoint appeared"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
    std::thread::sleep(Duration::from_millis(150));
    child.kill().unwrap(); // SIGKILL on Unix
    child.wait().unwrap();
    assert!(
        !killed.join("result.json").exists(),
        "the run finished before it could be killed; make it longer"
    );
    ok(&["train", "--resume", killed.to_str().unwrap(), "--quiet"]);
    for f in ["episodes.csv", "eval.csv"] {
        let a = read(&full.join(f));
        let b = read(&killed.join(f));
        assert!(a.lines().count() > 10, "{f} too short");
        assert_eq!(a, b, "{f} differs after kill + resume");
    }
    // eval and render work on the run folder
    let line = ok(&["eval", killed.to_str().unwrap(), "--episodes", "5"]);
    assert!(line.contains("5 greedy episodes"), "{line}");
    let gif = d.join("ep.gif");
    ok(&[
        "render",
        killed.to_str().unwrap(),
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(read_bytes(&gif).starts_with(b"GIF8"));
    // an existing run folder is not overwritten
    let e = fails(&train_args(&cfg, full.to_str().unwrap(), &frames));
    assert!(e.contains("already holds a run"), "{e}");
}

fn read_bytes(p: &Path) -> Vec<u8> {
    std::fs::read(p).unwrap()
}

#[test]
fn stopped_run_resumes_to_the_same_csvs_and_run_json_is_complete() {
    let d = scratch("stop");
    let cfg = repo_config("climbing.toml");
    let frames = [
        "--set",
        "run.frames=4000",
        "--set",
        "run.checkpoint_every=1200",
        "--set",
        "algo.name=vdn",
    ];
    let a = d.join("a");
    let out = ok(&train_args(&cfg, a.to_str().unwrap(), &frames));
    assert!(
        out.lines().last().unwrap().starts_with("steps_per_s "),
        "{out}"
    );
    let b = d.join("b");
    let o = Command::new(env!("CARGO_BIN_EXE_chorus"))
        .args(train_args(&cfg, b.to_str().unwrap(), &frames))
        .env("CHORUS_STOP_AFTER_FRAMES", "2000")
        .output()
        .unwrap();
    assert!(!o.status.success());
    // a copy of the stopped run, to spoil its checkpoint below
    let c = d.join("c");
    std::fs::create_dir_all(&c).unwrap();
    for f in std::fs::read_dir(&b).unwrap() {
        let f = f.unwrap().path();
        std::fs::copy(&f, c.join(f.file_name().unwrap())).unwrap();
    }
    ok(&["train", "--resume", b.to_str().unwrap(), "--quiet"]);
    for f in ["episodes.csv", "eval.csv"] {
        assert_eq!(read(&a.join(f)), read(&b.join(f)), "{f}");
    }
    // a checkpoint of another layout version and a damaged one are named as such
    let ck = c.join("checkpoint.bin");
    let good = read_bytes(&ck);
    let mut other = good.clone();
    let v = u32::from_le_bytes([good[0], good[1], good[2], good[3]]);
    other[..4].copy_from_slice(&(v + 1).to_le_bytes());
    std::fs::write(&ck, &other).unwrap();
    let e = fails(&["train", "--resume", c.to_str().unwrap(), "--quiet"]);
    assert!(
        e.contains("checkpoint.bin")
            && e.contains(&format!("checkpoint version {}", v + 1))
            && e.contains(&format!("this build reads {v}")),
        "{e}"
    );
    std::fs::write(&ck, &good[..good.len() / 2]).unwrap();
    let e = fails(&["train", "--resume", c.to_str().unwrap(), "--quiet"]);
    assert!(
        e.contains("checkpoint.bin is not a Chorus checkpoint"),
        "{e}"
    );
    // without a checkpoint (a run killed before its first) the run starts over, to the same end
    std::fs::remove_file(&ck).unwrap();
    ok(&["train", "--resume", c.to_str().unwrap(), "--quiet"]);
    assert_eq!(read(&a.join("episodes.csv")), read(&c.join("episodes.csv")));
    let eps = read(&a.join("episodes.csv"));
    assert_eq!(
        eps.lines().next().unwrap(),
        "step,episode,return_ext,return_int,length,success"
    );
    assert_eq!(eps.lines().count(), 1 + 4000 / 40);
    let ev = read(&a.join("eval.csv"));
    assert_eq!(
        ev.lines().next().unwrap(),
        "step,return_mean,return_std,success_rate"
    );
    assert_eq!(ev.lines().count(), 1 + 4);
    let info: serde_json::Value = serde_json::from_str(&read(&a.join("run.json"))).unwrap();
    assert_eq!(info["algorithm"], "vdn+jim");
    assert_eq!(info["setting"], "climbing_grid/2a-c30");
    assert_eq!(info["config"]["value"]["batch_size"], 8);
    assert_eq!(info["config"]["value"]["per_alpha"], 0.6);
    assert!(info["machine"].as_str().unwrap().contains("cores"));
    assert!(info["commit"].is_string());
}

#[test]
fn a_diverging_run_stops_with_a_clear_message() {
    let d = scratch("nan");
    let cfg = repo_config("climbing.toml");
    let r = d.join("r");
    let e = fails(&train_args(
        &cfg,
        r.to_str().unwrap(),
        &[
            "--set",
            "run.frames=20000",
            "--set",
            "run.checkpoint_every=200",
            "--set",
            "value.lr=1e30",
            "--set",
            "value.max_grad_norm=1e30",
        ],
    ));
    assert!(e.contains("non-finite") && e.contains("checkpoint"), "{e}");
    assert!(r.join("checkpoint.bin").exists());
}

#[test]
fn an_experiment_writes_summary_and_plots() {
    let d = scratch("exp");
    let base = repo_config("climbing.toml");
    let exp = d.join("tiny.toml");
    std::fs::write(
        &exp,
        format!(
            r#"[experiment]
name = "tiny"
figure = "Fig. 4.5"
base = "{base}"
settings = ["climbing_grid/2a-c30", "climbing_grid/2a-c200"]
seeds = 2

[budget.quick]
"run.frames" = 800
"run.eval_every" = 400
"run.eval_episodes" = 2
"value.batch_size" = 4
"value.hidden" = 16
"e2s_noveld.hidden" = 16

[[algorithm]]
name = "qmix"
[algorithm.set]
"algo.intrinsic" = "none"

[[algorithm]]
name = "qmix+jim"
[algorithm.set]
"algo.intrinsic" = "e2s-noveld"
"#
        ),
    )
    .unwrap();
    let out = d.join("out");
    let args = [
        "experiment",
        exp.to_str().unwrap(),
        "--jobs",
        "2",
        "--settings",
        "climbing_grid/2a-c200",
        "--out",
        out.to_str().unwrap(),
    ];
    ok(&args);
    let s: serde_json::Value = serde_json::from_str(&read(&out.join("summary.json"))).unwrap();
    assert_eq!(s["experiment"], "tiny");
    assert_eq!(s["budget"], "quick");
    let groups = s["groups"].as_array().unwrap();
    assert_eq!(groups.len(), 2);
    for g in groups {
        assert_eq!(g["setting"], "climbing_grid/2a-c200");
        assert_eq!(g["n_runs"], 2);
        assert!(g["n_optimal"].as_u64().unwrap() <= 2);
        assert!(g["steps_per_s"].as_f64().unwrap() > 0.0);
        let runs = g["runs"].as_array().unwrap();
        assert_eq!(runs[0]["seed"], 1);
        assert!(runs[1]["final_return"].is_f64());
        assert!(runs[1]["optimal"].is_boolean());
        // the training return: the episodes that ended in the last 10% of the run's frames
        for r in runs {
            let dir = out
                .join("runs")
                .join(g["algorithm"].as_str().unwrap())
                .join("climbing_grid_2a-c200")
                .join(format!("seed{}", r["seed"]));
            let eps: Vec<(f64, f64)> = read(&dir.join("episodes.csv"))
                .lines()
                .skip(1)
                .map(|l| {
                    let f: Vec<f64> = l.split(',').map(|x| x.parse().unwrap()).collect();
                    (f[0], f[2])
                })
                .collect();
            let end = eps.last().unwrap().0;
            let tail: Vec<f64> = eps
                .iter()
                .filter(|e| e.0 > 0.9 * end)
                .map(|e| e.1)
                .collect();
            let want = tail.iter().sum::<f64>() / tail.len() as f64;
            let got = r["train_return"].as_f64().unwrap();
            assert!((got - want).abs() <= 1e-9, "{got} vs {want}");
        }
    }
    assert_eq!(groups[1]["algorithm"], "qmix+jim");
    let md = read(&out.join("summary.md"));
    assert!(md.contains("positive reward: 0.06% (1 of 1600)"), "{md}");
    for p in [
        "climbing_grid_2a-c200_eval.png",
        "climbing_grid_2a-c200_final.png",
        "climbing_grid_2a-c200_reward.png",
        "climbing_grid_2a-c200_train.png",
    ] {
        assert!(
            read_bytes(&out.join("plots").join(p)).starts_with(b"\x89PNG"),
            "{p}"
        );
    }
    // marl_eval.json: env → task → algorithm → run_SEED → step_i …, absolute_metrics last, with
    // each evaluation's mean greedy return and success rate from eval.csv
    let text = read(&out.join("marl_eval.json"));
    let m: serde_json::Value = serde_json::from_str(&text).unwrap();
    for alg in ["qmix", "qmix+jim"] {
        for seed in [1, 2] {
            let run = &m["climbing_grid"]["2a-c200"][alg][format!("run_{seed}")];
            let dir = out
                .join("runs")
                .join(alg)
                .join("climbing_grid_2a-c200")
                .join(format!("seed{seed}"));
            let rows: Vec<Vec<f64>> = read(&dir.join("eval.csv"))
                .lines()
                .skip(1)
                .map(|l| l.split(',').map(|x| x.parse().unwrap()).collect())
                .collect();
            assert_eq!(rows.len(), 2, "{alg} {seed}");
            assert_eq!(run.as_object().unwrap().len(), rows.len() + 1);
            for (i, r) in rows.iter().enumerate() {
                let st = &run[format!("step_{i}")];
                assert_eq!(st["step_count"].as_f64().unwrap(), r[0]);
                assert_eq!(st["episode_return"][0].as_f64().unwrap(), r[1]);
                assert_eq!(st["success_rate"][0].as_f64().unwrap(), r[3]);
            }
            let last = rows.last().unwrap();
            assert_eq!(
                run["absolute_metrics"]["episode_return"][0]
                    .as_f64()
                    .unwrap(),
                last[1]
            );
        }
    }
    // marl-eval takes a run's keys in file order, its last one as absolute_metrics
    let (s0, s1, abs) = (
        text.find("\"step_0\"").unwrap(),
        text.find("\"step_1\"").unwrap(),
        text.find("\"absolute_metrics\"").unwrap(),
    );
    assert!(s0 < s1 && s1 < abs, "{text}");
    // a second call reuses the finished runs: their result files are not written again
    let result = out
        .join("runs")
        .join("qmix")
        .join("climbing_grid_2a-c200")
        .join("seed1")
        .join("result.json");
    let before = std::fs::metadata(&result).unwrap().modified().unwrap();
    ok(&args);
    assert_eq!(
        std::fs::metadata(&result).unwrap().modified().unwrap(),
        before
    );
    let e = fails(&[
        "experiment",
        exp.to_str().unwrap(),
        "--settings",
        "climbing_grid/2a-c999",
    ]);
    assert!(e.contains("2a-c999"), "{e}");
    let e = fails(&["experiment", "no-such-experiment"]);
    assert!(e.contains("no-such-experiment"), "{e}");
    let e = fails(&["experiment", d.to_str().unwrap()]);
    assert!(e.contains("is a folder"), "{e}");
    // the folder's runs are of 800 frames: another budget neither keeps nor summarises them
    let o = out.to_str().unwrap();
    let sets = ["--set", "run.frames=1200"];
    for only in [&[][..], &["--summary-only"][..]] {
        let mut v = vec!["experiment", exp.to_str().unwrap(), "--out", o];
        v.extend_from_slice(&sets);
        v.extend_from_slice(only);
        let e = fails(&v);
        assert!(e.contains("trained for 800 frames"), "{e}");
    }
    // a selection none of whose runs exists leaves summary.md alone
    let summary = read(&out.join("summary.md"));
    let e = fails(&[
        "experiment",
        exp.to_str().unwrap(),
        "--out",
        o,
        "--summary-only",
        "--first-seed",
        "7",
    ]);
    assert!(e.contains("none of the 8 planned runs"), "{e}");
    assert_eq!(read(&out.join("summary.md")), summary);
}

#[test]
fn one_thread_and_two_give_the_same_csvs() {
    // with a second core the learner and the intrinsic modules update side by side; the
    // numbers must not depend on it (LIM: several modules, e2s-noveld: RND and E3B)
    let d = scratch("threads");
    let cfg = repo_config("climbing.toml");
    let extra = [
        "--set",
        "run.frames=3000",
        "--set",
        "run.checkpoint_every=0",
        "--set",
        "algo.intrinsic_mode=local",
    ];
    let mut csvs = Vec::new();
    for threads in ["1", "2"] {
        let out = d.join(format!("t{threads}"));
        let o = Command::new(env!("CARGO_BIN_EXE_chorus"))
            .args(train_args(&cfg, out.to_str().unwrap(), &extra))
            .env("CHORUS_NN_THREADS", threads)
            .output()
            .unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        csvs.push((read(&out.join("episodes.csv")), read(&out.join("eval.csv"))));
    }
    assert!(csvs[0].0.lines().count() > 50, "too few episodes");
    assert_eq!(csvs[0], csvs[1], "CSVs depend on the thread count");
}

/// MAPPO (the Language agents of `predator_prey.toml`) through the same workflow: a run stopped
/// between rollouts resumes to the same CSVs (the environments' unfinished episodes, their
/// generators and the recurrent states are in the checkpoint), and eval/render work on its
/// folder.
#[test]
fn mappo_run_resumes_to_the_same_csvs() {
    let d = scratch("mappo");
    let args = |out: &Path| -> Vec<String> {
        run_args(
            "predator_prey.toml",
            out,
            &[
                "env.preset=magym-5x5",
                "run.frames=2400",
                "run.eval_every=800",
                "run.eval_episodes=2",
                "run.checkpoint_every=400",
                "mappo.n_envs=8",
                "mappo.rollout_len=50",
                "mappo.epochs=2",
                "mappo.hidden=16",
                "language.dataset_size=500",
                "algo.language_stop_after=1600",
            ],
        )
    };
    let a = d.join("a");
    let aa = args(&a);
    let out = ok(&aa.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(
        out.lines().last().unwrap().starts_with("steps_per_s "),
        "{out}"
    );
    let b = d.join("b");
    assert_resumes_to(&a, &b, &args(&b), 1200, "language");
    assert!(read(&a.join("eval.csv"))
        .starts_with("step,return_mean,return_std,success_rate,message_accuracy\n"));
    let updates = read(&a.join("updates.csv"));
    let header: Vec<&str> = updates.lines().next().unwrap().split(',').collect();
    let per_agent: Vec<usize> = (0..header.len())
        .filter(|&k| header[k].starts_with("return_agent_"))
        .collect();
    assert_eq!(per_agent.len(), 2, "{header:?}");
    assert_eq!(header.last(), Some(&"sample_message"));
    // this preset gives each predator the team reward: every per-agent return is the team's
    let ret_col = header.iter().position(|&h| h == "return_mean").unwrap();
    let cap_col = header.iter().position(|&h| h == "captures_mean").unwrap();
    for line in updates.lines().skip(1) {
        let f: Vec<&str> = line.split(',').collect();
        let team: f64 = f[ret_col].parse().unwrap();
        let finished: usize = f[2].parse().unwrap();
        let caught: f64 = f[cap_col].parse().unwrap();
        if finished == 0 {
            assert!(caught.is_nan(), "{line}");
        } else {
            // magym-5x5 has 1 prey
            assert!((0.0..=1.0).contains(&caught), "{line}");
        }
        for &k in &per_agent {
            let r: f64 = f[k].parse().unwrap();
            if finished == 0 {
                assert!(r.is_nan(), "no episode ended: {line}");
            } else {
                assert!((team - r).abs() < 1e-6, "{line}");
            }
        }
    }
    let info: serde_json::Value = serde_json::from_str(&read(&a.join("run.json"))).unwrap();
    assert_eq!(info["algorithm"], "language");
    assert_eq!(info["config"]["mappo"]["n_envs"], 8);
    let line = ok(&["eval", b.to_str().unwrap(), "--episodes", "3"]);
    assert!(line.contains("3 greedy episodes"), "{line}");
    let gif = d.join("ep.gif");
    ok(&[
        "render",
        b.to_str().unwrap(),
        "--out",
        gif.to_str().unwrap(),
    ]);
    assert!(read_bytes(&gif).starts_with(b"GIF8"));
    // the intrinsic modes that only ablate `e2s-noveld` are refused with MAPPO as with QMIX
    let mut bad = args(&d.join("c"));
    bad.extend([
        "--set".into(),
        "algo.intrinsic=rnd".into(),
        "--set".into(),
        "algo.intrinsic_mode=llec".into(),
    ]);
    let e = fails(&bad.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    assert!(e.contains("algo.intrinsic_mode"), "{e}");
    // Emergent-Discrete (its Gumbel draws in rollout and update) resumes exactly too
    let ed = |out: &Path| -> Vec<String> {
        let mut a = args(out);
        for kv in [
            "language.dataset_size=0",
            "algo.language_stop_after=0",
            "algo.comm=emergent-discrete",
        ] {
            a.extend(["--set".into(), kv.into()]);
        }
        a
    };
    let (da, db) = (d.join("da"), d.join("db"));
    ok_v(&ed(&da));
    assert_resumes_to(&da, &db, &ed(&db), 1200, "emergent-discrete");
    let info: serde_json::Value = serde_json::from_str(&read(&da.join("run.json"))).unwrap();
    assert_eq!(info["algorithm"], "emergent-discrete");
    // its sample messages are the words it sent (always max_len of them)
    let upd = read(&da.join("updates.csv"));
    let sample = upd.lines().last().unwrap().rsplit(",\"").next().unwrap();
    assert!(
        sample.starts_with("0: ") && !sample.starts_with("0:  "),
        "{sample}"
    );
    // Frozen-K stops the Language variant's oracle only; a dataset needs language losses
    for (set, key) in [
        ("algo.comm=oracle", "algo.language_stop_after"),
        ("algo.comm=no-comm", "language.dataset_size"),
    ] {
        let mut bad = args(&d.join("e"));
        if key == "language.dataset_size" {
            bad.extend(["--set".into(), "algo.language_stop_after=0".into()]);
        }
        bad.extend(["--set".into(), set.into()]);
        let e = fails(&bad.iter().map(|s| s.as_str()).collect::<Vec<_>>());
        assert!(e.contains(key), "{set}: {e}");
    }
}

/// MAPPO with JIM (`configs/climbing_mappo.toml`): the episodic state of every environment
/// copy's intrinsic module is checkpointed mid-episode, so a run stopped between rollouts and
/// resumed ends with the CSVs of an uninterrupted one; intrinsic returns are logged apart.
#[test]
fn mappo_with_jim_resumes_to_the_same_csvs() {
    let d = scratch("mappo_jim");
    let args = |out: &Path, mode: &str| -> Vec<String> {
        let m = format!("algo.intrinsic_mode={mode}");
        run_args(
            "climbing_mappo.toml",
            out,
            &[
                "env.preset=2a-c30",
                "run.frames=2400",
                "run.eval_every=800",
                "run.eval_episodes=2",
                "run.checkpoint_every=400",
                "mappo.n_envs=4",
                "mappo.rollout_len=25", // not a multiple of D = 40: checkpoints fall mid-episode
                "mappo.epochs=2",
                "mappo.hidden=16",
                &m,
            ],
        )
    };
    for (mode, name) in [("joint", "mappo+jim"), ("local", "mappo+lim")] {
        let a = d.join(format!("a_{mode}"));
        ok_v(&args(&a, mode));
        let b = d.join(format!("b_{mode}"));
        assert_resumes_to(&a, &b, &args(&b, mode), 1100, mode);
        let episodes = read(&a.join("episodes.csv"));
        let ints: Vec<f64> = episodes
            .lines()
            .skip(1)
            .map(|l| l.split(',').nth(3).unwrap().parse().unwrap())
            .collect();
        assert!(ints.len() > 40, "{}", ints.len());
        assert!(
            ints.iter().all(|&r| r > 0.0),
            "{mode}: intrinsic returns {ints:?}"
        );
        let updates = read(&a.join("updates.csv"));
        let header: Vec<&str> = updates.lines().next().unwrap().split(',').collect();
        let col = |n: &str| header.iter().position(|&h| h == n).unwrap();
        let last: Vec<&str> = updates.lines().last().unwrap().split(',').collect();
        let rnd: f64 = last[col("int_rnd_loss")].parse().unwrap();
        assert!(rnd > 0.0, "{mode}: RND loss {rnd}");
        assert!(last[col("return_int_mean")].parse::<f64>().unwrap() > 0.0);
        let info: serde_json::Value = serde_json::from_str(&read(&a.join("run.json"))).unwrap();
        assert_eq!(info["algorithm"], name);
    }
    // without intrinsic rewards the columns say so (NaN), and the climbing game counts no captures
    let c = d.join("none");
    let mut plain = args(&c, "joint");
    plain.extend(["--set".into(), "algo.intrinsic=none".into()]);
    ok(&plain.iter().map(|s| s.as_str()).collect::<Vec<_>>());
    let updates = read(&c.join("updates.csv"));
    let header: Vec<&str> = updates.lines().next().unwrap().split(',').collect();
    let last: Vec<&str> = updates.lines().last().unwrap().split(',').collect();
    for k in ["return_int_mean", "int_rnd_loss", "captures_mean"] {
        let v = last[header.iter().position(|&h| h == k).unwrap()];
        assert_eq!(v, "NaN", "{k}");
    }
}

/// `chorus train configs/CONFIG --out OUT --quiet` with one `--set` per entry of `sets`.
fn run_args(config: &str, out: &Path, sets: &[&str]) -> Vec<String> {
    let mut v: Vec<String> = vec![
        "train".into(),
        repo_config(config),
        "--out".into(),
        out.to_str().unwrap().into(),
        "--quiet".into(),
    ];
    for s in sets {
        v.extend(["--set".to_string(), s.to_string()]);
    }
    v
}

/// `chorus train configs/predator_prey.toml` with tiny MAPPO settings (4 rollouts of 50 steps,
/// 2 epochs, hidden 16, no warm-up, one final checkpoint) on `preset` into `out`, then `sets`.
fn tiny_pp(out: &Path, preset: &str, frames: u64, sets: &[&str]) -> Vec<String> {
    let f = format!("run.frames={frames}");
    let p = format!("env.preset={preset}");
    let all: Vec<&str> = [
        p.as_str(),
        f.as_str(),
        "run.eval_every=100000",
        "run.eval_episodes=1",
        "run.checkpoint_every=0",
        "mappo.n_envs=4",
        "mappo.rollout_len=50",
        "mappo.epochs=2",
        "mappo.hidden=16",
        "mappo.warmup_steps=0",
    ]
    .into_iter()
    .chain(sets.iter().copied())
    .collect();
    run_args("predator_prey.toml", out, &all)
}

/// Runs `args(b)` stopped after `stop_after` frames (`CHORUS_STOP_AFTER_FRAMES`), resumes it,
/// and asserts its episodes, eval and updates CSVs equal those of the uninterrupted run in `a`
/// (already trained), each longer than 3 lines.
fn assert_resumes_to(a: &Path, b: &Path, args: &[String], stop_after: u64, what: &str) {
    let o = Command::new(env!("CARGO_BIN_EXE_chorus"))
        .args(args)
        .env("CHORUS_STOP_AFTER_FRAMES", stop_after.to_string())
        .output()
        .unwrap();
    assert!(!o.status.success(), "{what}: the stopped run did not stop");
    ok(&["train", "--resume", b.to_str().unwrap(), "--quiet"]);
    for f in ["episodes.csv", "eval.csv", "updates.csv"] {
        let x = read(&a.join(f));
        assert!(x.lines().count() > 3, "{what}: {f} too short");
        assert_eq!(
            x,
            read(&b.join(f)),
            "{what}: {f} differs after stop + resume"
        );
    }
}

fn ok_v(v: &[String]) -> String {
    ok(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>())
}

fn fails_v(v: &[String]) -> String {
    fails(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>())
}

/// `run.init_from` (the thesis' 9×9 → 15×15 transfer, §5.5.2): a new run starts from a trained
/// run's networks. With learning rates of 1e-12 one update changes nothing visible, so the
/// fine-tuned run's greedy episodes equal the source's; a fresh run's do not; the 15×15
/// transfer loads; a missing folder or a source of another variant is an error naming the key.
#[test]
fn init_from_starts_from_a_trained_run() {
    let d = scratch("init_from");
    let cfg = repo_config("predator_prey.toml");
    let base = |out: &Path, frames: u64| tiny_pp(out, "thesis-9x9", frames, &[]);
    let run = |v: Vec<String>| ok_v(&v);
    let src = d.join("src_seed1");
    run(base(&src, 1000));
    let src_s = src.to_str().unwrap().to_string();
    let greedy = |dir: &Path| -> String {
        let line = ok(&["eval", dir.to_str().unwrap(), "--episodes", "4"]);
        line.split_once("): ").unwrap().1.trim().to_string()
    };
    let frozen = |out: &Path, init: bool| -> Vec<String> {
        let mut v = base(out, 200);
        v.extend(
            ["mappo.lr=1e-12", "language.lr=1e-12"]
                .iter()
                .flat_map(|s| ["--set".to_string(), s.to_string()]),
        );
        if init {
            v.extend(["--set".into(), format!("run.init_from={src_s}")]);
        }
        v
    };
    let tuned = d.join("tuned");
    run(frozen(&tuned, true));
    let fresh = d.join("fresh");
    run(frozen(&fresh, false));
    let (a, b, c) = (greedy(&src), greedy(&tuned), greedy(&fresh));
    assert_eq!(a, b, "the fine-tuned run must act as its source");
    assert_ne!(
        a, c,
        "a fresh run should act otherwise (else this test shows nothing)"
    );
    let info: serde_json::Value = serde_json::from_str(&read(&tuned.join("run.json"))).unwrap();
    assert_eq!(info["config"]["run"]["init_from"], src_s.as_str());
    // the thesis' transfer: the 9×9 agents go on training on 15×15
    let big = d.join("big");
    let mut v = base(&big, 200);
    v.extend([
        "--set".into(),
        "env.preset=thesis-15x15".into(),
        "--set".into(),
        format!("run.init_from={src_s}"),
    ]);
    run(v);
    // errors name the key; nothing is left behind
    let missing = d.join("nowhere");
    let mut v = base(&d.join("e1"), 200);
    v.extend([
        "--set".into(),
        format!("run.init_from={}", missing.display()),
    ]);
    let e = fails_v(&v);
    assert!(e.contains("run.init_from") && e.contains("nowhere"), "{e}");
    let mut v = base(&d.join("e2"), 200);
    v.extend([
        "--set".into(),
        "algo.comm=no-comm".into(),
        "--set".into(),
        format!("run.init_from={src_s}"),
    ]);
    let e = fails_v(&v);
    assert!(e.contains("run.init_from") && e.contains("tensor"), "{e}");
    assert!(!d.join("e1").exists() && !d.join("e2").exists());
    // an experiment starts each seed from that seed's source run (`{seed}`)
    let exp = d.join("ft.toml");
    let from = d.join("src_seed{seed}");
    std::fs::write(
        &exp,
        format!(
            r#"[experiment]
name = "ft"
figure = "Fig. 5.6"
base = "{cfg}"
settings = ["predator_prey/thesis-15x15"]
seeds = 1

[budget.quick]
"run.frames" = 200
"run.eval_every" = 200
"run.eval_episodes" = 1
"mappo.n_envs" = 4
"mappo.rollout_len" = 50
"mappo.epochs" = 1
"mappo.hidden" = 16

[[algorithm]]
name = "language"
[algorithm.set]
"run.init_from" = "{}"
"#,
            from.display()
        ),
    )
    .unwrap();
    let out = d.join("ft_out");
    ok(&[
        "experiment",
        exp.to_str().unwrap(),
        "--out",
        out.to_str().unwrap(),
    ]);
    let job = out.join("runs/language/predator_prey_thesis-15x15/seed1/run.json");
    let info: serde_json::Value = serde_json::from_str(&read(&job)).unwrap();
    assert_eq!(info["config"]["run"]["init_from"], src_s.as_str());
}

/// Zero-shot teaming (`chorus team`, thesis Table 5.2): a team of one run's own agents plays the
/// greedy episodes `chorus eval` plays (same seeds, same return); a team mixing a run with a copy
/// of itself plays as the run alone (every slot's messages, tokens or contexts, come from the
/// model that owns the slot); mixed teams of different runs are scored per composition; bad
/// compositions and mixed variants are errors.
#[test]
fn zero_shot_teams_mix_runs() {
    let d = scratch("team");
    let train = |out: &Path, sets: &[&str]| ok_v(&tiny_pp(out, "magym-5x5", 800, sets));
    let (a, b, c) = (d.join("a"), d.join("b"), d.join("c"));
    train(&a, &[]);
    train(&b, &["run.seed=2"]);
    train(&c, &["algo.comm=no-comm"]);
    let (e1, e2) = (d.join("e1"), d.join("e2"));
    train(
        &e1,
        &["algo.comm=emergent-continuous", "mappo.context_dim=2"],
    );
    let copy = |from: &Path, to: &Path| {
        std::fs::create_dir_all(to).unwrap();
        for f in ["run.json", "checkpoint.bin"] {
            std::fs::copy(from.join(f), to.join(f)).unwrap();
        }
    };
    // the same labels, but a different task or different networks: not teamable
    let (f, e3) = (d.join("f"), d.join("e3"));
    train(&f, &["env.config.n_agents=3"]);
    train(
        &e3,
        &["algo.comm=emergent-continuous", "mappo.context_dim=4"],
    );
    let a2 = d.join("a2");
    copy(&a, &a2);
    copy(&e1, &e2);
    let p = |x: &Path| x.to_str().unwrap().to_string();
    let team = |runs: &[&Path], comp: &str, teams: &str, eps: &str| -> String {
        let mut v = vec!["team".to_string()];
        v.extend(runs.iter().map(|r| p(r)));
        v.extend(
            ["--composition", comp, "--teams", teams, "--episodes", eps]
                .iter()
                .map(|s| s.to_string()),
        );
        ok(&v.iter().map(|s| s.as_str()).collect::<Vec<_>>())
    };
    let row = |out: &str, comp: &str| -> String {
        out.lines()
            .find_map(|l| l.strip_prefix(&format!("{comp} ")))
            .unwrap_or_else(|| panic!("no row {comp} in {out}"))
            .to_string()
    };
    // one run's own team = `chorus eval` with the same seeds
    let own = row(&team(&[&a], "AA", "1", "4"), "AA");
    let ev = ok(&["eval", &p(&a), "--episodes", "4"]);
    let ev_mean = ev
        .split("return ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap();
    assert_eq!(own.split(' ').next().unwrap(), ev_mean, "{own} vs {ev}");
    // a run mixed with a copy of itself plays as itself (Language tokens, E-C contexts)
    assert_eq!(
        row(&team(&[&a, &a2], "AB", "3", "4"), "AB"),
        row(&team(&[&a], "AA", "3", "4"), "AA")
    );
    assert_eq!(
        row(&team(&[&e1, &e2], "AB", "3", "4"), "AB"),
        row(&team(&[&e1], "AA", "3", "4"), "AA")
    );
    // mixed teams of different runs, every team's score in the JSON report
    let json = d.join("team.json");
    let out = ok(&[
        "team",
        &p(&a),
        &p(&b),
        "--composition",
        "AA,AB",
        "--teams",
        "3",
        "--episodes",
        "3",
        "--json",
        &p(&json),
    ]);
    assert!(
        out.starts_with("language on predator_prey/magym-5x5"),
        "{out}"
    );
    let r: serde_json::Value = serde_json::from_str(&read(&json)).unwrap();
    assert_eq!(r["compositions"].as_array().unwrap().len(), 2);
    assert_eq!(r["compositions"][1]["scores"].as_array().unwrap().len(), 3);
    // errors
    for (runs, comp, want) in [
        (vec![&a], "AAA", "one letter per agent"),
        (vec![&a], "AB", "different runs"),
        (vec![&a, &c], "AB", "one variant"),
        (vec![&a, &f], "AB", "different environment configurations"),
        (vec![&f, &a], "AB", "different environment configurations"),
        (vec![&e1, &e3], "AB", "networks of different sizes"),
    ] {
        let mut v = vec!["team".to_string()];
        v.extend(runs.iter().map(|r| p(r)));
        v.extend(["--composition".to_string(), comp.to_string()]);
        let e = fails_v(&v);
        assert!(e.contains(want), "{comp}: {e}");
    }
}

/// Interaction (`chorus interact`, thesis Fig. 5.8): the three conditions give action
/// probabilities and frequencies that sum to 1; the message changes the probabilities (constant ≠ none, and one-step equals
/// constant on its first step only, so it differs from both); the same seed gives the same
/// output; an unknown word and a run without a word channel are errors.
#[test]
fn interaction_messages_steer_the_agents() {
    let d = scratch("interact");
    let train = |out: &Path, comm: &str| {
        let c = format!("algo.comm={comm}");
        ok_v(&tiny_pp(out, "thesis-15x15-2a", 800, &[&c]))
    };
    let (a, c) = (d.join("lang"), d.join("none"));
    train(&a, "language");
    train(&c, "no-comm");
    let json = d.join("i.json");
    let args = [
        "interact",
        a.to_str().unwrap(),
        "--message",
        "prey north west",
        "--episodes",
        "200",
        "--json",
        json.to_str().unwrap(),
    ];
    let out = ok(&args);
    assert!(out.contains("message \"Prey North West\""), "{out}");
    assert_eq!(out, ok(&args), "same seed, same output");
    let r: serde_json::Value = serde_json::from_str(&read(&json)).unwrap();
    let freq = |k: usize| -> Vec<f64> {
        r["conditions"][k]["probabilities"]
            .as_array()
            .unwrap()
            .iter()
            .map(|x| x.as_f64().unwrap())
            .collect()
    };
    let (none, constant, one) = (freq(0), freq(1), freq(2));
    for f in [&none, &constant, &one] {
        assert_eq!(f.len(), 5);
        assert!((f.iter().sum::<f64>() - 1.0).abs() < 1e-5, "{f:?}");
    }
    for k in 0..3 {
        let f = r["conditions"][k]["frequencies"].as_array().unwrap();
        let s: f64 = f.iter().map(|x| x.as_f64().unwrap()).sum();
        assert!((s - 1.0).abs() < 1e-9, "{f:?}");
    }
    assert_ne!(none, constant);
    assert_ne!(one, constant);
    assert_ne!(one, none);
    let e = fails(&["interact", a.to_str().unwrap(), "--message", "prey dragon"]);
    assert!(e.contains("dragon"), "{e}");
    let e = fails(&["interact", c.to_str().unwrap(), "--message", "prey north"]);
    assert!(e.contains("no word messages"), "{e}");
}

/// `--summary-only` on a folder that holds no experiment names it instead of failing on a file.
#[test]
fn summary_only_without_runs_names_the_folder() {
    let d = scratch("nosummary").join("missing");
    let e = fails(&[
        "experiment",
        "fig5.5",
        "--summary-only",
        "--out",
        d.to_str().unwrap(),
    ]);
    assert!(
        e.contains("missing") && e.contains("no experiment output"),
        "{e}"
    );
}

/// A run folder whose files were changed by hand is judged before anything trains: a finished
/// run is not retrained, a `run.json` with an invalid config is rejected naming the key (it used
/// to loop forever on `run.eval_every = 0`), a CSV cut below what the checkpoint recorded is an
/// error (it used to be padded with NUL bytes), and a closed stderr does not stop a run from
/// writing its results (it used to panic in the logger).
#[test]
fn edited_run_folders_are_errors_and_a_closed_stderr_is_harmless() {
    let d = scratch("edited");
    let cfg = repo_config("climbing_matrix_run.toml");
    let run = d.join("r");
    let r = run.to_str().unwrap();
    ok(&[
        "train",
        &cfg,
        "--out",
        r,
        "--quiet",
        "--set",
        "run.frames=300",
    ]);
    let e = fails(&["train", "--resume", r]);
    assert!(e.contains("is complete") && e.contains("run.frames"), "{e}");
    // a longer budget continues it
    let info = read(&run.join("run.json"));
    let longer = info.replacen("\"frames\": 300", "\"frames\": 600", 1);
    assert_ne!(info, longer, "run.json has no `\"frames\": 300`");
    std::fs::write(run.join("run.json"), &longer).unwrap();
    ok(&["train", "--resume", r, "--quiet"]);
    let zero = longer
        .replacen("\"frames\": 600", "\"frames\": 900", 1)
        .replace(
            &format!("\"eval_every\": {}", eval_every(&longer)),
            "\"eval_every\": 0",
        );
    std::fs::write(run.join("run.json"), &zero).unwrap();
    let e = fails(&["train", "--resume", r]);
    assert!(
        e.contains("run.eval_every") && e.contains("run.json"),
        "{e}"
    );
    std::fs::write(
        run.join("run.json"),
        longer.replacen("\"frames\": 600", "\"frames\": 900", 1),
    )
    .unwrap();
    let csv = read(&run.join("episodes.csv"));
    std::fs::write(run.join("episodes.csv"), &csv[..csv.len() / 2]).unwrap();
    let e = fails(&["train", "--resume", r]);
    assert!(e.contains("episodes.csv") && e.contains("cut"), "{e}");
    // stderr closed from the start: the run still finishes and writes result.json
    let quiet_less = d.join("q");
    let o = Command::new(env!("CARGO_BIN_EXE_chorus"))
        .args(["train", &cfg, "--out", quiet_less.to_str().unwrap()])
        .args(["--set", "run.frames=300"])
        .stderr(closed_pipe())
        .output()
        .unwrap();
    assert!(o.status.success(), "exit {:?}", o.status);
    assert!(quiet_less.join("result.json").is_file());
}

/// The `run.eval_every` value written in a run.json.
fn eval_every(run_json: &str) -> String {
    let at = run_json
        .find("\"eval_every\": ")
        .expect("eval_every in run.json")
        + 14;
    run_json[at..]
        .chars()
        .take_while(|c| c.is_ascii_digit())
        .collect()
}

/// The write end of a pipe whose read end is already closed (writes fail with EPIPE).
fn closed_pipe() -> Stdio {
    let mut child = Command::new("true")
        .stdin(Stdio::piped())
        .spawn()
        .expect("spawning true");
    let w = child.stdin.take().unwrap();
    child.wait().unwrap();
    Stdio::from(w)
}

/// `--jobs 0` and `--seeds 0` are errors before anything runs (`--jobs 0` used to start the whole
/// experiment on one job).
#[test]
fn zero_jobs_or_seeds_are_errors() {
    let d = scratch("zerojobs");
    for (flag, msg) in [
        ("--jobs", "--jobs must be at least 1"),
        ("--seeds", "--seeds must be at least 1"),
    ] {
        let e = fails(&[
            "experiment",
            "climbing_matrix",
            flag,
            "0",
            "--out",
            d.to_str().unwrap(),
        ]);
        assert!(e.contains(msg), "{flag} 0: {e}");
    }
    assert!(!d.join("summary.json").exists());
}
