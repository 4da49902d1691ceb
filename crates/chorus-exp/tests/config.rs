//! Loading run configs with `--set` overrides: a combination of settings is judged once every
//! override is applied, while unknown keys and wrong types still name the override that brought
//! them.

use chorus_exp::config::Config;
use std::path::PathBuf;

fn repo_config(name: &str) -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("../../configs")
        .join(name)
}

fn sets(s: &[&str]) -> Vec<String> {
    s.iter().map(|x| x.to_string()).collect()
}

#[test]
fn overrides_are_validated_together() {
    let pp = repo_config("predator_prey.toml");
    // switching the Language config to QMIX needs both overrides; either order is valid
    for order in [
        ["algo.name=qmix", "algo.comm=none"],
        ["algo.comm=none", "algo.name=qmix"],
    ] {
        let cfg = Config::load(&pp, &sets(&order)).unwrap_or_else(|e| panic!("{order:?}: {e}"));
        assert_eq!(cfg.algorithm_name(), "qmix");
    }
    // the first half alone is still an error naming the key that is wrong with it
    let e = Config::load(&pp, &sets(&["algo.name=qmix"]))
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("algo.comm")
            && e.contains("predator_prey.toml")
            && e.contains("--set algo.name"),
        "{e}"
    );
    // an invalid combination names every override applied
    let e = Config::load(
        &repo_config("climbing.toml"),
        &sets(&["algo.intrinsic_mode=eec", "algo.intrinsic=rnd"]),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("algo.intrinsic_mode")
            && e.contains("--set algo.intrinsic_mode")
            && e.contains("--set algo.intrinsic"),
        "{e}"
    );
}

#[test]
fn a_typo_still_names_its_own_override() {
    let e = Config::load(
        &repo_config("climbing.toml"),
        &sets(&["algo.name=vdn", "value.hiddn=3", "run.frames=10"]),
    )
    .unwrap_err()
    .to_string();
    assert!(
        e.contains("hiddn") && e.contains("with --set value.hiddn"),
        "{e}"
    );
    assert!(!e.contains("run.frames"), "{e}");
}

#[test]
fn an_override_can_repair_the_file() {
    let d = std::env::temp_dir().join(format!("chorus-config-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    let p = d.join("zero.toml");
    std::fs::write(&p, "[env]\nname = \"climbing_grid\"\n[run]\nframes = 0\n").unwrap();
    let e = Config::load(&p, &[]).unwrap_err().to_string();
    assert!(e.contains("run.frames") && e.contains("zero.toml"), "{e}");
    let cfg = Config::load(&p, &sets(&["run.frames=100"])).unwrap();
    assert_eq!(cfg.run.frames, 100);
    std::fs::remove_dir_all(&d).ok();
}

/// Values a config can hold but no run can use are errors naming the key at load time: a bad
/// preset of a matrix game is blamed on `env.preset` (it used to be blamed on `run.success`,
/// whose `auto` rule reads the game's payoffs), a non-finite number in `env.config` names its
/// key (JSON, which the environments read, turned it into `null`), a number TOML cannot hold is
/// out of range (it used to be taken for a string), and sizes far past any machine's memory are
/// refused (they used to panic with `capacity overflow` or abort in the allocator).
#[test]
fn unusable_values_are_errors_naming_the_key() {
    let matrix = repo_config("climbing_matrix_run.toml");
    let climbing = repo_config("climbing.toml");
    let pp = repo_config("predator_prey.toml");
    let err = |path: &PathBuf, s: &[&str]| {
        Config::load(path, &sets(s))
            .map(|_| ())
            .expect_err(&format!("{s:?} should be refused"))
            .to_string()
    };
    for (path, s, want) in [
        (&matrix, vec!["env.preset=foo"], "`env.preset`"),
        (
            &climbing,
            vec!["env.config.c_plus=nan"],
            "`env.config.c_plus`",
        ),
        (
            &climbing,
            vec!["env.config.c_plus=-inf"],
            "`env.config.c_plus`",
        ),
        (
            &climbing,
            vec!["run.seed=99999999999999999999"],
            "out of range",
        ),
        (&climbing, vec!["value.lr=1e999"], "out of range"),
        (
            &climbing,
            vec!["run.success=reward_at_least:nan"],
            "run.success",
        ),
        (&climbing, vec!["value.hidden=100000000"], "value.hidden"),
        (&climbing, vec!["qmix.embed=1000000000"], "qmix.embed"),
        (
            &climbing,
            vec!["e2s_noveld.embed=4611686018427387904"],
            "e2s_noveld.embed",
        ),
        (
            &climbing,
            vec!["run.eval_episodes=100000000000"],
            "run.eval_episodes",
        ),
        (
            &pp,
            vec!["mappo.context_dim=1000000000"],
            "mappo.context_dim",
        ),
        (
            &pp,
            vec!["mappo.n_envs=5000", "mappo.rollout_len=5000"],
            "mappo.n_envs",
        ),
        (
            &pp,
            vec!["language.dataset_size=100000000000"],
            "language.dataset_size",
        ),
        (&pp, vec!["mappo.adam_eps=0"], "mappo.adam_eps"),
    ] {
        let e = err(path, &s);
        assert!(e.contains(want), "{s:?}: `{want}` not in: {e}");
    }
    // the edges are accepted
    for (path, s) in [
        (&climbing, vec!["value.hidden=16384"]),
        (&pp, vec!["mappo.n_envs=4096", "mappo.rollout_len=1024"]),
        (&climbing, vec!["run.success=reward_at_least:-3.5"]),
        (&climbing, vec!["run.seed=9223372036854775807"]),
    ] {
        Config::load(path, &sets(&s)).unwrap_or_else(|e| panic!("{s:?}: {e}"));
    }
    // an experiment file is not a run config
    let e = Config::load(&repo_config("demo.toml"), &[])
        .unwrap_err()
        .to_string();
    assert!(e.contains("experiment file"), "{e}");
}
