//! Runs the built `chorus` binary: every command once, and every class of bad input, which must
//! end with a one-line `error:` message on stderr and a non-zero exit, never a panic.

use serde_json::Value;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};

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

/// Asserts a clean failure and returns the error line.
fn fails(args: &[&str]) -> String {
    let o = chorus(args);
    let err = String::from_utf8_lossy(&o.stderr).to_string();
    assert!(!o.status.success(), "chorus {args:?} should fail");
    assert_eq!(o.status.code(), Some(1), "chorus {args:?}: {err}");
    assert!(!err.contains("panicked"), "chorus {args:?} panicked: {err}");
    assert_eq!(err.trim_end().lines().count(), 1, "not one line: {err}");
    assert!(err.starts_with("error: "), "{err}");
    err
}

/// A scratch directory unique to the test.
fn scratch(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("chorus-cli-test-{}-{name}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

fn write(dir: &Path, name: &str, text: &str) -> String {
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p.to_str().unwrap().to_string()
}

fn read_json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap()).unwrap()
}

#[test]
fn help_everywhere() {
    for args in [
        vec!["--help"],
        vec!["env", "--help"],
        vec!["env", "list", "--help"],
        vec!["env", "rollout", "--help"],
        vec!["env", "render", "--help"],
        vec!["env", "bench", "--help"],
    ] {
        let out = ok(&args);
        assert!(out.contains("Usage"), "{args:?}: {out}");
    }
}

#[test]
fn list_shows_every_environment_and_preset() {
    let out = ok(&["env", "list"]);
    for name in [
        "climbing_matrix",
        "penalty",
        "climbing_grid",
        "simple_spread",
        "simple_reference",
        "simple_speaker_listener",
        "coordinated_placement",
        "box_pushing",
        "predator_prey",
    ] {
        assert!(out.contains(name), "{name} missing:\n{out}");
    }
    for preset in ["thesis-9x9", "magym-7x7", "2a-c50", "4a-c0.9", "k-25"] {
        assert!(out.contains(preset), "{preset} missing");
    }
    let json: Value = serde_json::from_str(&ok(&["env", "list", "--json"])).unwrap();
    let rows = json.as_array().unwrap();
    let pp = rows
        .iter()
        .find(|r| r["name"] == "predator_prey" && r["preset"] == "thesis-9x9")
        .unwrap();
    assert_eq!(pp["n_agents"], 4);
    assert_eq!(pp["obs_dims"][0], 27);
    assert_eq!(pp["n_actions"][0], 5);
    assert_eq!(pp["has_oracle"], true);
}

#[test]
fn rollout_random_predator_prey_with_messages() {
    let d = scratch("rollout-random");
    let out = d.join("t.json");
    let o = out.to_str().unwrap();
    ok(&[
        "env",
        "rollout",
        "predator_prey",
        "--seed",
        "4",
        "--steps",
        "5",
        "--out",
        o,
    ]);
    let t = read_json(&out);
    assert_eq!(t["env"], "predator_prey");
    assert_eq!(t["initial"]["obs"].as_array().unwrap().len(), 4);
    assert_eq!(t["initial"]["obs"][0].as_array().unwrap().len(), 27);
    assert_eq!(t["initial"]["messages"].as_array().unwrap().len(), 4);
    let steps = t["steps"].as_array().unwrap();
    assert!(!steps.is_empty() && steps.len() <= 5);
    for s in steps {
        assert_eq!(s["actions"].as_array().unwrap().len(), 4);
        assert!(s["messages"][0].is_string());
        assert!(s["terminated"].is_boolean() && s["truncated"].is_boolean());
    }
    // Same seed, same trajectory.
    let out2 = d.join("t2.json");
    let o2 = out2.to_str().unwrap();
    ok(&[
        "env",
        "rollout",
        "predator_prey",
        "--seed",
        "4",
        "--steps",
        "5",
        "--out",
        o2,
    ]);
    assert_eq!(read_json(&out2), t);
}

#[test]
fn rollout_from_state_and_actions_climbing_spike() {
    // Both agents on their spike cells (D = 40: cells 10 and 8) and staying there: R+ = 12.
    let d = scratch("rollout-climb");
    let state = write(&d, "s.json", r#"{"agents": [10, 8]}"#);
    let actions = write(&d, "a.json", "[[2, 2], [0, 2]]");
    let out = d.join("t.json");
    let o = out.to_str().unwrap();
    ok(&[
        "env",
        "rollout",
        "climbing_grid",
        "--state",
        &state,
        "--actions",
        &actions,
        "--out",
        o,
    ]);
    let t = read_json(&out);
    let steps = t["steps"].as_array().unwrap();
    assert_eq!(steps.len(), 2);
    assert_eq!(steps[0]["team_reward"], 12.0);
    assert_eq!(steps[0]["obs"][0][10], 1.0);
    // Agent 0 moves to cell 11: R = 12 - 30 * 0.25^2 = 10.125.
    assert_eq!(steps[1]["team_reward"], 10.125);
    assert_eq!(t["final_state"]["agents"], serde_json::json!([11, 8]));
}

#[test]
fn rollout_with_prey_actions_moves_the_preys() {
    let d = scratch("rollout-prey");
    let state = write(
        &d,
        "s.json",
        r#"{"agents": [[0,0],[0,1],[0,2],[0,3]], "preys": [[5,5],[7,7]]}"#,
    );
    let actions = write(&d, "a.json", "[[4,4,4,4],[4,4,4,4]]");
    // DOWN for prey 0 then RIGHT; prey 1 stays (NOOP = 4) then goes UP.
    let prey = write(&d, "p.json", "[[0,4],[3,2]]");
    let out = d.join("t.json");
    let o = out.to_str().unwrap();
    ok(&[
        "env",
        "rollout",
        "predator_prey",
        "--state",
        &state,
        "--actions",
        &actions,
        "--prey-actions",
        &prey,
        "--out",
        o,
    ]);
    let t = read_json(&out);
    assert_eq!(t["steps"][1]["prey_actions"], serde_json::json!([3, 2]));
    assert_eq!(
        t["final_state"]["preys"],
        serde_json::json!([[6, 6], [6, 7]])
    );
    // Two steps of -0.01 and nothing else.
    let r = t["return"].as_f64().unwrap();
    assert!((r + 0.02).abs() < 1e-6, "{r}");
}

#[test]
fn render_png_and_gif() {
    let d = scratch("render");
    let png = d.join("f.png");
    ok(&[
        "env",
        "render",
        "simple_spread",
        "--out",
        png.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // The caption band (step, reward) sits below the frame unless --no-caption.
    let bare = d.join("bare.png");
    ok(&[
        "env",
        "render",
        "simple_spread",
        "--no-caption",
        "--out",
        bare.to_str().unwrap(),
    ]);
    let height = |p: &Path| {
        let b = std::fs::read(p).unwrap();
        u32::from_be_bytes([b[20], b[21], b[22], b[23]])
    };
    assert!(height(&png) > height(&bare));
    let gif = d.join("e.gif");
    ok(&[
        "env",
        "render",
        "predator_prey",
        "--seed",
        "2",
        "--steps",
        "6",
        "--out",
        gif.to_str().unwrap(),
    ]);
    let bytes = std::fs::read(&gif).unwrap();
    assert_eq!(&bytes[..6], b"GIF89a");
    // An animated GIF has several image descriptors (0x2C after a graphic control block).
    let frames = bytes.windows(2).filter(|w| w == &[0x00, 0x2C]).count();
    assert!(frames >= 2, "{frames} frames");
}

#[test]
fn bench_ends_with_steps_per_second() {
    let out = ok(&["env", "bench", "simple_spread", "--steps", "2000"]);
    let last = out.trim_end().lines().last().unwrap();
    let n: u64 = last.strip_prefix("steps_per_s ").unwrap().parse().unwrap();
    assert!(n > 0);
    let out = ok(&[
        "env",
        "bench",
        "predator_prey",
        "-b",
        "8",
        "-t",
        "2",
        "--steps",
        "200",
    ]);
    assert!(out
        .trim_end()
        .lines()
        .last()
        .unwrap()
        .starts_with("steps_per_s "));
}

#[test]
fn bad_input_is_one_line_and_non_zero() {
    let d = scratch("errors");
    let out = d.join("o.json");
    let o = out.to_str().unwrap();
    let e = fails(&["env", "rollout", "nope", "--out", o]);
    assert!(
        e.contains("unknown environment 'nope'") && e.contains("predator_prey"),
        "{e}"
    );
    let e = fails(&[
        "env",
        "rollout",
        "predator_prey",
        "--preset",
        "x",
        "--out",
        o,
    ]);
    assert!(e.contains("thesis-9x9"), "{e}");
    let e = fails(&[
        "env",
        "render",
        "climbing_grid",
        "--preset",
        "2a-c7",
        "--out",
        d.join("h.png").to_str().unwrap(),
    ]);
    assert!(e.contains("unknown climbing_grid preset '2a-c7'"), "{e}");
    // the I/O cause is named once, not once by our message and again by the chain
    let missing = d.join("missing.toml");
    let e = fails(&["train", missing.to_str().unwrap()]);
    assert!(e.contains("missing.toml"), "{e}");
    assert_eq!(e.matches("os error 2").count(), 1, "{e}");
    let bad = write(&d, "bad.json", "[[0, 1");
    let e = fails(&["env", "rollout", "penalty", "--actions", &bad, "--out", o]);
    assert!(e.contains("not valid") && e.contains("bad.json"), "{e}");
    let three = write(&d, "three.json", "[[0, 1, 2]]");
    let e = fails(&["env", "rollout", "penalty", "--actions", &three, "--out", o]);
    assert!(
        e.contains("expected 2 actions") && e.contains("got 3"),
        "{e}"
    );
    let range = write(&d, "range.json", "[[4,4,4,4],[4,4,9,4]]");
    let e = fails(&[
        "env",
        "rollout",
        "predator_prey",
        "--actions",
        &range,
        "--out",
        o,
    ]);
    assert!(e.contains("step 2") && e.contains("out of range"), "{e}");
    let neg = write(&d, "neg.json", "[[0, -1]]");
    fails(&["env", "rollout", "penalty", "--actions", &neg, "--out", o]);
    let state = write(
        &d,
        "s.json",
        r#"{"agents": [[0,0],[0,1]], "preys": [[5,5],[7,7]]}"#,
    );
    let e = fails(&[
        "env",
        "rollout",
        "predator_prey",
        "--state",
        &state,
        "--out",
        o,
    ]);
    assert!(e.contains("expected 4 agents, got 2"), "{e}");
    let mpe_state = write(
        &d,
        "m.json",
        r#"{"agents": [{"pos": [0, 0]}], "landmarks": []}"#,
    );
    fails(&[
        "env",
        "rollout",
        "simple_spread",
        "--state",
        &mpe_state,
        "--out",
        o,
    ]);
    let missing = d.join("missing.json");
    let e = fails(&[
        "env",
        "rollout",
        "penalty",
        "--state",
        missing.to_str().unwrap(),
        "--out",
        o,
    ]);
    assert!(e.contains("missing.json"), "{e}");
    let e = fails(&[
        "env",
        "rollout",
        "penalty",
        "--config",
        r#"{"kk": 1}"#,
        "--out",
        o,
    ]);
    assert!(e.contains("kk"), "{e}");
    fails(&["env", "rollout", "penalty", "--config", "{", "--out", o]);
    let prey = write(&d, "p.json", "[[0]]");
    let e = fails(&[
        "env",
        "rollout",
        "penalty",
        "--prey-actions",
        &prey,
        "--out",
        o,
    ]);
    assert!(e.contains("scripted"), "{e}");
    let e = fails(&[
        "env",
        "render",
        "penalty",
        "--out",
        d.join("x.bmp").to_str().unwrap(),
    ]);
    assert!(e.contains(".png"), "{e}");
    let e = fails(&["env", "bench", "penalty", "--batch", "0"]);
    assert!(e.contains("--batch"), "{e}");
    let e = fails(&[
        "env",
        "rollout",
        "penalty",
        "--out",
        "/nonexistent-dir/x.json",
    ]);
    assert!(e.contains("/nonexistent-dir/x.json"), "{e}");
}
