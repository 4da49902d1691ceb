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
