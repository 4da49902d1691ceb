//! MAPPO learns small tasks within a fixed seed budget, and its runs are reproducible.

use chorus_learn::comm::language::LanguageConfig;
use chorus_learn::onpolicy::{OnPolicySetup, OnPolicyTrainer};
use chorus_learn::ppo::mappo::Comm;
use chorus_learn::ppo::MappoConfig;
use chorus_learn::{EpisodeStats, LearnError};

fn trainer(env: &str, preset: &str, cfg: MappoConfig, seed: u64) -> OnPolicyTrainer {
    trainer_comm(env, preset, cfg, Comm::None, seed)
}

fn trainer_comm(
    env: &str,
    preset: &str,
    cfg: MappoConfig,
    comm: Comm,
    seed: u64,
) -> OnPolicyTrainer {
    trainer_lang(env, preset, cfg, comm, LanguageConfig::default(), seed)
}

fn trainer_lang(
    env: &str,
    preset: &str,
    cfg: MappoConfig,
    comm: Comm,
    language: LanguageConfig,
    seed: u64,
) -> OnPolicyTrainer {
    let setup = OnPolicySetup {
        mappo: cfg,
        comm,
        language,
        frames: 1_000_000,
        seed,
        language_stop_after: 0,
        intrinsic: Default::default(),
    };
    let (env, preset) = (env.to_string(), preset.to_string());
    OnPolicyTrainer::new(
        move || {
            chorus_zoo::make(&env, Some(&preset)).map_err(|e| LearnError::Checkpoint(e.to_string()))
        },
        &setup,
    )
    .unwrap()
}

fn mean_return(eps: &[EpisodeStats]) -> f64 {
    eps.iter().map(|e| e.return_ext).sum::<f64>() / eps.len().max(1) as f64
}

/// Two predators on ma-gym's 5×5 grid: a random team collects step costs and −0.5 penalties
/// (about −5 per episode); within 80 updates of 16 × 100 steps MAPPO's team stops paying them
/// (the mean return of the last 10 rollouts is at least 2 above that of the first 3). Whether
/// it then learns to capture, or to stay away from the prey (the local optimum the thesis
/// reports on 15×15, Fig. B.1), depends on the budget; this test asserts only the improvement.
#[test]
fn mappo_improves_on_predator_prey_5x5() {
    let cfg = MappoConfig {
        hidden: 32,
        n_envs: 16,
        rollout_len: 100,
        epochs: 4,
        warmup_steps: 0,
        lr: 1e-3,
        ..MappoConfig::default()
    };
    let mut tr = trainer("predator_prey", "magym-5x5", cfg, 1);
    let mut first = Vec::new();
    for _ in 0..3 {
        tr.train_rollout(&mut first).unwrap();
    }
    let mut last = Vec::new();
    for k in 3..80 {
        let mut eps = Vec::new();
        tr.train_rollout(&mut eps).unwrap();
        if k >= 70 {
            last.extend(eps);
        }
    }
    let (f, l) = (mean_return(&first), mean_return(&last));
    eprintln!("first 3 rollouts {f:.2}, last 10 rollouts {l:.2}");
    assert!(l > f + 2.0, "first {f:.2} last {l:.2}");
}

/// Same seed and settings, same numbers.
#[test]
fn mappo_is_deterministic() {
    let cfg = MappoConfig {
        hidden: 16,
        n_envs: 4,
        rollout_len: 30,
        epochs: 2,
        ..MappoConfig::default()
    };
    let run = || {
        let mut tr = trainer("predator_prey", "magym-5x5", cfg.clone(), 5);
        let mut eps = Vec::new();
        let mut losses = Vec::new();
        for _ in 0..3 {
            let st = tr.train_rollout(&mut eps).unwrap();
            losses.push((st.actor_loss, st.value_loss, st.entropy));
        }
        (eps, losses, tr.learner.params.data.clone())
    };
    let (a, b) = (run(), run());
    assert_eq!(a.0, b.0);
    assert_eq!(a.1, b.1);
    assert_eq!(a.2, b.2);
}

/// The one-step penalty game with k = 0 (no miscoordination cost): both agents must pick the
/// same corner action for 10; MAPPO's greedy joint policy reaches 10.
#[test]
fn mappo_solves_the_penalty_game_without_penalty() {
    let cfg = MappoConfig {
        hidden: 16,
        n_envs: 32,
        rollout_len: 8,
        epochs: 4,
        warmup_steps: 0,
        lr: 3e-3,
        ..MappoConfig::default()
    };
    let mut tr = trainer("penalty", "k0", cfg, 3);
    let mut eps = Vec::new();
    for k in 0..150 {
        eps.clear();
        let t0 = std::time::Instant::now();
        let st = tr.train_rollout(&mut eps).unwrap();
        // the latest rollout's and update's times, as `chorus train` shows them
        let (roll_s, upd_s) = tr.last_times;
        assert!(roll_s > 0.0 && upd_s > 0.0, "{roll_s} {upd_s}");
        assert!(roll_s + upd_s <= t0.elapsed().as_secs_f64());
        if k % 25 == 0 {
            eprintln!(
                "update {k}: return {:.2} entropy {:.3}",
                mean_return(&eps),
                st.entropy
            );
        }
    }
    let mut env = chorus_zoo::make("penalty", Some("k0")).unwrap();
    let r = tr.evaluate(env.as_mut(), 7).return_ext;
    eprintln!("greedy {r}, training mean {:.2}", mean_return(&eps));
    assert!((r - 10.0).abs() < 1e-6, "greedy return {r}");
}

/// Every communication variant runs a few updates on Predator-Prey, deterministically, and the
/// language variants report message accuracy.
#[test]
fn every_comm_variant_trains() {
    let cfg = MappoConfig {
        hidden: 16,
        n_envs: 4,
        rollout_len: 20,
        epochs: 2,
        context_dim: 4,
        dynamic_weights: true,
        ..MappoConfig::default()
    };
    for comm in [
        Comm::NoComm,
        Comm::Language,
        Comm::Oracle,
        Comm::EmergentContinuous,
        Comm::Observations,
        Comm::NoCommLanguage,
        Comm::OracleNoLanguage,
        Comm::EmergentDiscrete,
    ] {
        let run = || {
            let mut tr = trainer_comm("predator_prey", "thesis-9x9", cfg.clone(), comm, 2);
            let mut eps = Vec::new();
            let mut out = Vec::new();
            for _ in 0..2 {
                let st = tr.train_rollout(&mut eps).unwrap();
                out.push((st.actor_loss, st.value_loss, st.clip_loss, st.capt_loss));
                assert!(st.actor_loss.is_finite() && st.value_loss.is_finite());
                assert_eq!(
                    st.clip_loss != 0.0,
                    comm.language_losses(),
                    "{comm:?}: clip loss {}",
                    st.clip_loss
                );
            }
            if comm == Comm::Language {
                assert!(tr.last_accuracy.messages > 0);
            }
            let mut env = chorus_zoo::make("predator_prey", Some("thesis-9x9")).unwrap();
            let ev = tr.evaluate(env.as_mut(), 3);
            assert_eq!(
                ev.message_accuracy.is_nan(),
                comm != Comm::Language,
                "{comm:?}"
            );
            (out, tr.learner.params.data.clone())
        };
        let (a, b) = (run(), run());
        assert_eq!(a, b, "{comm:?} is not deterministic");
    }
}

fn tiny(comm: Comm, lang: LanguageConfig) -> OnPolicyTrainer {
    tiny_with(comm, lang, false, true)
}

/// [`tiny`] with `message_pg` as given, and with no update before the collected rollout
/// unless `warm`.
fn tiny_with(comm: Comm, lang: LanguageConfig, message_pg: bool, warm: bool) -> OnPolicyTrainer {
    // H = 16: with fewer units, a row whose ReLUs are all off makes the next layer norm divide
    // by √ε, and finite differences cross that kink
    let cfg = MappoConfig {
        message_pg,
        hidden: 16,
        n_hidden: 1,
        n_envs: 2,
        rollout_len: 4,
        epochs: 1,
        context_dim: 3,
        value_norm: false,
        dynamic_weights: false,
        warmup_steps: 0,
        ..MappoConfig::default()
    };
    let setup = OnPolicySetup {
        mappo: cfg,
        comm,
        language: lang,
        frames: 1000,
        seed: 9,
        language_stop_after: 0,
        intrinsic: Default::default(),
    };
    let mut tr = OnPolicyTrainer::new(
        || {
            chorus_zoo::make("predator_prey", Some("thesis-9x9"))
                .map_err(|e| LearnError::Checkpoint(e.to_string()))
        },
        &setup,
    )
    .unwrap();
    // a few updates first, so that the policy is not at its initial symmetric point
    let mut eps = Vec::new();
    if warm {
        tr.train_rollout(&mut eps).unwrap();
    }
    tr.collect(&mut eps).unwrap();
    tr
}

fn tiny_lang() -> LanguageConfig {
    LanguageConfig {
        embed_dim: 3,
        hidden: 4,
        batch_size: 100_000,
        ..LanguageConfig::default()
    }
}

/// The central finite difference of [`OnPolicyTrainer::probe_loss`] in parameter entry `j`
/// (step 1e-3 relative, at least 1e-3).
fn central_difference(tr: &mut OnPolicyTrainer, j: usize) -> f64 {
    let x = tr.learner.params.data[j];
    let h = 1e-3 * x.abs().max(1.0);
    tr.learner.params.data[j] = x + h;
    let lp = tr.probe_loss(4).unwrap().total_loss;
    tr.learner.params.data[j] = x - h;
    let lm = tr.probe_loss(4).unwrap().total_loss;
    tr.learner.params.data[j] = x;
    (lp - lm) / (2.0 * h as f64)
}

/// Central finite differences of [`OnPolicyTrainer::probe_loss`] on three entries of every
/// parameter tensor against `grad`: `(entries checked, mismatches)`.
fn fd_mismatches(
    tr: &mut OnPolicyTrainer,
    grad: &[f32],
) -> (usize, Vec<(String, usize, f64, f64)>) {
    let names: Vec<(String, usize, usize)> = tr
        .learner
        .params
        .infos()
        .iter()
        .map(|i| (i.name.clone(), i.offset, i.len))
        .collect();
    let (mut checked, mut bad) = (0, Vec::new());
    for (name, off, len) in &names {
        let step = (len / 3).max(1);
        for j in (*off..off + len).step_by(step).take(3) {
            let num = central_difference(tr, j);
            let ana = grad[j] as f64;
            checked += 1;
            if (num - ana).abs() > 3e-3 + 5e-2 * num.abs().max(ana.abs()) {
                bad.push((name.clone(), j - off, ana, num));
            }
        }
    }
    (checked, bad)
}

/// The whole loss of a language-agent update (PPO actor and value terms of all four agents,
/// the communication encoders reading the encoded broadcast, CLIP and captioning) has the
/// gradient of its central finite differences (within 3e-3 + 5% relative), on a tiny model,
/// for three entries of every tensor; the same for Emergent-Continuous, whose messages couple
/// the agents' graphs. For each, a gradient off by 30% fails the same comparison.
#[test]
fn whole_update_gradients_match_finite_differences() {
    for comm in [Comm::Language, Comm::EmergentContinuous] {
        let mut tr = tiny(comm, tiny_lang());
        let base = tr.probe_loss(4).unwrap();
        assert!(base.total_loss.is_finite());
        let grad = tr.learner.params.grad.clone();
        let (checked, bad) = fd_mismatches(&mut tr, &grad);
        assert!(checked > 100, "{comm:?}: {checked}");
        assert!(
            bad.is_empty(),
            "{comm:?}: {} of {checked} wrong: {:?}",
            bad.len(),
            &bad[..bad.len().min(6)]
        );
        let wrong: Vec<f32> = grad.iter().map(|g| g * 1.3).collect();
        let (_, bad) = fd_mismatches(&mut tr, &wrong);
        assert!(
            bad.len() > checked / 10,
            "{comm:?}: a wrong gradient passed: {}",
            bad.len()
        );
    }
}

/// Each variant sends gradients where the thesis says (seed-code §2.4 "Gradient paths"):
/// Oracle+No-Language gives the language modules none; Language's RL loss reaches the language
/// encoder but not the speaker (its messages are token ids); Emergent-Continuous's speaker
/// learns from the listeners' RL loss; No-Comm+Language trains the language modules only
/// through the language losses.
#[test]
fn each_variant_wires_the_right_gradients() {
    let groups = |comm: Comm, lang: LanguageConfig| {
        let mut tr = tiny(comm, lang);
        tr.probe_loss(1).unwrap();
        tr.learner.grad_groups()
    };
    let [spk, enc, lang_enc, dec, clip] = groups(Comm::OracleNoLanguage, tiny_lang());
    assert!(enc > 0.0, "the communication encoders learn from RL");
    assert_eq!((spk, lang_enc, dec, clip), (0.0, 0.0, 0.0, 0.0));
    // Language with both language losses weighted 0: only the RL loss is left
    let rl_only = LanguageConfig {
        capt_weight: 0.0,
        clip_weight: 0.0,
        ..tiny_lang()
    };
    let [spk, enc, lang_enc, dec, clip] = groups(Comm::Language, rl_only);
    assert!(
        enc > 0.0 && lang_enc > 0.0,
        "RL reaches the language encoder: {lang_enc}"
    );
    assert_eq!(
        (spk, dec, clip),
        (0.0, 0.0, 0.0),
        "no RL gradient to the speaker"
    );
    // and with them, the speaker, decoder and CLIP encoder learn
    let [spk, _, lang_enc, dec, clip] = groups(Comm::Language, tiny_lang());
    assert!(spk > 0.0 && lang_enc > 0.0 && dec > 0.0 && clip > 0.0);
    let [spk, enc, _, _, _] = groups(Comm::EmergentContinuous, tiny_lang());
    assert!(
        spk > 0.0 && enc > 0.0,
        "the speaker learns through the listeners"
    );
    let [spk, enc, lang_enc, dec, clip] = groups(Comm::NoCommLanguage, tiny_lang());
    assert_eq!(enc, 0.0);
    assert!(spk > 0.0 && lang_enc > 0.0 && dec > 0.0 && clip > 0.0);
}

/// A one-step referential game: the speaker (agent 0) sees one of `K` targets as a one-hot,
/// the listener (agent 1) sees nothing and must pick the target (reward 1, else 0). The
/// oracle describes the speaker's view with the target's word and the listener's with nothing,
/// so only agents that communicate can beat chance (1/K).
struct Referential {
    spec: chorus_env::EnvSpec,
    k: usize,
    target: usize,
    rng: chorus_rng::Rng,
    oracle: RefOracle,
}

const K: usize = 4;

struct RefOracle;

impl chorus_env::Oracle for RefOracle {
    fn vocab(&self) -> &[&'static str] {
        &["<SOS>", "<EOS>", "t0", "t1", "t2", "t3"]
    }
    fn max_len(&self) -> usize {
        1
    }
    fn describe(&self, obs: &[f32], out: &mut [u32]) -> usize {
        out.fill(0);
        match obs.iter().position(|&x| x > 0.5) {
            Some(k) => {
                out[0] = 2 + k as u32;
                out[1] = 1;
                1
            }
            None => {
                out[0] = 1;
                0
            }
        }
    }
}

impl Referential {
    fn with_targets(k: usize) -> Referential {
        let mut spec = chorus_env::EnvSpec::uniform("referential", 2, k, k, 1);
        spec.n_actions = vec![1, k];
        Referential {
            spec,
            k,
            target: 0,
            rng: chorus_rng::Rng::new(0),
            oracle: RefOracle,
        }
    }
    fn observe(&self, obs: &mut [f32]) {
        obs.fill(0.0);
        obs[self.target] = 1.0;
    }
}

impl chorus_env::Env for Referential {
    fn spec(&self) -> &chorus_env::EnvSpec {
        &self.spec
    }
    fn reset(&mut self, seed: u64, obs: &mut [f32]) {
        self.rng = chorus_rng::Rng::new(seed);
        self.target = self.rng.index(self.k);
        self.observe(obs);
    }
    fn step(&mut self, a: &[usize], obs: &mut [f32], r: &mut [f32]) -> chorus_env::StepOutcome {
        let rew = if a[1] == self.target { 1.0 } else { 0.0 };
        r.fill(rew);
        self.observe(obs);
        chorus_env::StepOutcome {
            team_reward: rew,
            terminated: true,
            truncated: false,
        }
    }
    fn state_json(&self) -> serde_json::Value {
        serde_json::json!({ "target": self.target })
    }
    fn reset_to_json(
        &mut self,
        s: &serde_json::Value,
        seed: u64,
        obs: &mut [f32],
    ) -> Result<(), chorus_env::EnvError> {
        self.rng = chorus_rng::Rng::new(seed);
        self.target = s["target"].as_u64().unwrap_or(0) as usize % self.k;
        self.observe(obs);
        Ok(())
    }
    fn oracle(&self) -> Option<&dyn chorus_env::Oracle> {
        Some(&self.oracle)
    }
    fn render(&self) -> chorus_env::Frame {
        chorus_env::Frame::new(1, 1, chorus_env::Rgb(0, 0, 0))
    }
}

/// Mean team reward of the last 5 of 120 updates of 64 one-step episodes each, seed 1, and
/// the ε of the ε-oracle at the end.
fn referential_score(comm: Comm) -> (f64, f64) {
    referential_score_n(comm, 120)
}

fn referential_score_n(comm: Comm, updates: usize) -> (f64, f64) {
    let tr = referential_trainer(comm, updates, LanguageConfig::default(), 0);
    last_rollouts_score(tr, updates)
}

/// Mean team reward of the last 5 of `updates` rollouts, and the final ε.
fn last_rollouts_score(mut tr: OnPolicyTrainer, updates: usize) -> (f64, f64) {
    let mut last = Vec::new();
    for k in 0..updates {
        let mut eps = Vec::new();
        tr.train_rollout(&mut eps).unwrap();
        if k + 5 >= updates {
            last.extend(eps);
        }
    }
    (mean_return(&last), tr.eps)
}

/// The referential game's trainer (120 updates × 64 one-step episodes in the tests);
/// `lang` overrides the language table's dataset settings.
fn referential_trainer(
    comm: Comm,
    updates: usize,
    lang: LanguageConfig,
    stop_after: u64,
) -> OnPolicyTrainer {
    referential_trainer_with(comm, updates, lang, stop_after, K, 1, |_| {})
}

/// [`referential_trainer`] on a game of `k ≤ 4` targets from `seed`, with the MAPPO settings
/// changed by `set`.
fn referential_trainer_with(
    comm: Comm,
    updates: usize,
    lang: LanguageConfig,
    stop_after: u64,
    k: usize,
    seed: u64,
    set: impl FnOnce(&mut MappoConfig),
) -> OnPolicyTrainer {
    let mut cfg = MappoConfig {
        hidden: 16,
        n_envs: 64,
        rollout_len: 1,
        epochs: 4,
        context_dim: 4,
        lr: 3e-3,
        warmup_steps: 0,
        eps_steps: 4000,
        ..MappoConfig::default()
    };
    set(&mut cfg);
    let setup = OnPolicySetup {
        mappo: cfg,
        comm,
        language: LanguageConfig {
            hidden: 16,
            lr: 0.01,
            batch_size: 128,
            ..lang
        },
        frames: updates as u64 * 64,
        seed,
        language_stop_after: stop_after,
        intrinsic: Default::default(),
    };
    OnPolicyTrainer::new(move || Ok(Box::new(Referential::with_targets(k))), &setup).unwrap()
}

/// The referential game is solved (≥ 0.9) by the Language agents (generated messages once ε
/// has decayed: ε < 0.03 over the last updates) and by Emergent-Continuous, and not by No
/// Communication (≤ 0.4; chance is 0.25). Emergent-Discrete does not solve this 4-target
/// game (see the next test).
#[test]
fn referential_game_needs_communication() {
    let (lang, eps) = referential_score(Comm::Language);
    assert!(
        eps < 0.03,
        "the language agents still hear the oracle: ε = {eps}"
    );
    let (cont, _) = referential_score(Comm::EmergentContinuous);
    let (none, _) = referential_score(Comm::NoComm);
    eprintln!("language {lang:.3} emergent-continuous {cont:.3} no-comm {none:.3}");
    assert!(lang >= 0.9, "language {lang}");
    assert!(cont >= 0.9, "emergent-continuous {cont}");
    assert!(none <= 0.4, "no-comm {none}");
}

/// Emergent-Discrete (straight-through Gumbel-softmax speaker, trained only through its
/// listener) and Language (on its generated messages, ε < 0.03) solve the 2-target
/// referential game: the last 5 of 200 rollouts score ≥ 0.9 in each of seeds 1–3 for
/// Emergent-Discrete (measured 0.96–0.98) and seed 1 for Language, while No Communication
/// stays at chance (≤ 0.6; chance is 0.5). On the 4-target game of the test above it stalls near 0.5 (two targets
/// told apart, seeds 1–3, 300 rollouts): a speaker whose two targets share a word does not
/// find a third, the known weakness of a straight-through estimator at word level.
#[test]
fn emergent_discrete_solves_the_two_target_referential_game() {
    let updates = 200;
    let score_eps = |comm, seed| {
        let tr =
            referential_trainer_with(comm, updates, LanguageConfig::default(), 0, 2, seed, |_| {});
        last_rollouts_score(tr, updates)
    };
    let score = |comm, seed| score_eps(comm, seed).0;
    let ed: Vec<f64> = (1..=3)
        .map(|seed| score(Comm::EmergentDiscrete, seed))
        .collect();
    let none = score(Comm::NoComm, 1);
    // the same game, the same budget: the Language agents solve it on their own messages
    let (lang, eps) = score_eps(Comm::Language, 1);
    eprintln!("emergent-discrete {ed:.3?} language {lang:.3} (ε {eps:.4}) no-comm {none:.3}");
    for (k, s) in ed.iter().enumerate() {
        assert!(*s >= 0.9, "emergent-discrete seed {}: {s}", k + 1);
    }
    assert!(
        eps < 0.03,
        "the language agents still hear the oracle: ε = {eps}"
    );
    assert!(lang >= 0.9, "language {lang}");
    assert!(none <= 0.6, "no-comm {none}");
}

/// `mappo.message_pg` (a policy gradient on the sampled words besides the straight-through
/// gradient): Emergent-Discrete solves the 2-target game on each of seeds 1–3, the last 5 of
/// 200 rollouts ≥ 0.9 (measured 1.000 each, where the straight-through speaker alone scores
/// 0.96–0.98, the test above). With any other variant the setting is an error naming it, and
/// so is an update on a rollout that holds no sentence log-probabilities.
#[test]
fn message_policy_gradient_solves_the_two_target_game() {
    let updates = 200;
    for seed in 1..=3 {
        let pg = |c: &mut MappoConfig| c.message_pg = true;
        let tr = referential_trainer_with(
            Comm::EmergentDiscrete,
            updates,
            LanguageConfig::default(),
            0,
            2,
            seed,
            pg,
        );
        let (s, _) = last_rollouts_score(tr, updates);
        eprintln!("emergent-discrete + message_pg, seed {seed}: {s:.3}");
        assert!(s >= 0.9, "seed {seed}: {s}");
    }
    let setup = OnPolicySetup {
        mappo: MappoConfig {
            message_pg: true,
            n_envs: 2,
            ..MappoConfig::default()
        },
        comm: Comm::Language,
        language: LanguageConfig::default(),
        frames: 100,
        seed: 1,
        language_stop_after: 0,
        intrinsic: Default::default(),
    };
    let err = OnPolicyTrainer::new(|| Ok(Box::new(Referential::with_targets(2))), &setup)
        .err()
        .expect("message_pg with Language is refused")
        .to_string();
    assert!(err.contains("mappo.message_pg"), "{err}");
    // an update on a rollout collected without the sentences' log-probabilities is an error,
    // not an out-of-bounds read
    let mut tr = referential_trainer_with(
        Comm::EmergentDiscrete,
        1,
        LanguageConfig::default(),
        0,
        2,
        1,
        |c| c.message_pg = true,
    );
    let layout = tr.learner.layout().clone();
    let mut roll = chorus_learn::ppo::mappo::Rollout::new(1, 4, &layout, 16, 2);
    let err = tr
        .learner
        .update(&mut roll, 0, &mut chorus_rng::Rng::new(1))
        .expect_err("a rollout without sentence log-probabilities is refused")
        .to_string();
    assert!(err.contains("mappo.message_pg"), "{err}");
}

/// `mappo.message_pg`'s gradient is that of its terms: a straight-through word row's value is
/// the sent one-hot, so the loss depends on the speakers' decoder (its GRU and output layer)
/// only through the sentences' log-probabilities and entropies, and its central finite
/// differences are the message surrogate's and entropy's gradient alone. Two trainers that
/// differ only in `message_pg` (same seed and rollout, the same conditional Gumbel draws)
/// have decoder gradients whose difference matches those finite differences (within 3e-3 +
/// 5% relative, three entries of each tensor); the difference off by 30% fails; without
/// `message_pg` the finite differences are 0 (the decoder learns through its listeners only).
/// (This check found the first version's log-probabilities teacher-forced on the
/// straight-through rows, which leaked each word's soft-sample derivative into the next
/// word's log-probability: 0.136 against 0.149 on a decoder output bias.)
#[test]
fn message_policy_gradient_matches_finite_differences() {
    // no update before the rollout: the two learners' parameters must be the same
    let mut off = tiny_with(Comm::EmergentDiscrete, tiny_lang(), false, false);
    let mut on = tiny_with(Comm::EmergentDiscrete, tiny_lang(), true, false);
    assert_eq!(off.learner.params.data, on.learner.params.data);
    off.probe_loss(4).unwrap();
    on.probe_loss(4).unwrap();
    let delta: Vec<f32> = on
        .learner
        .params
        .grad
        .iter()
        .zip(&off.learner.params.grad)
        .map(|(a, b)| a - b)
        .collect();
    let decoder: Vec<(usize, usize)> = on
        .learner
        .params
        .infos()
        .iter()
        .filter(|i| i.name.contains("decoder.gru") || i.name.contains("decoder.out"))
        .map(|i| (i.offset, i.len))
        .collect();
    assert!(decoder.len() >= 4, "{decoder:?}");
    let (mut checked, mut bad, mut bad_wrong, mut nonzero) = (0, Vec::new(), 0, 0);
    for &(o, len) in &decoder {
        for j in (o..o + len).step_by((len / 3).max(1)).take(3) {
            let num = central_difference(&mut on, j);
            let ana = delta[j] as f64;
            let tol = |a: f64| 3e-3 + 5e-2 * num.abs().max(a.abs());
            checked += 1;
            nonzero += usize::from(num.abs() > 1e-4);
            if (num - ana).abs() > tol(ana) {
                bad.push((j, ana, num));
            }
            if (num - 1.3 * ana).abs() > tol(1.3 * ana) {
                bad_wrong += 1;
            }
            let without = central_difference(&mut off, j);
            assert!(without.abs() < 1e-6, "entry {j}: {without}");
        }
    }
    assert!(bad.is_empty(), "{} of {checked} wrong: {bad:?}", bad.len());
    assert!(nonzero > checked / 2, "{nonzero} of {checked} non-zero");
    assert!(
        bad_wrong > checked / 10,
        "a wrong gradient passed: {bad_wrong}"
    );
}

/// Frozen-K (thesis §5.5.2): once `language_stop_after` frames are done, ε is 0, the
/// language learner's parameters no longer change (the agents' still do) and the message
/// accuracy is still measured against the oracle; with a language dataset the language
/// learner goes on training on stored examples while the dataset stops growing.
#[test]
fn frozen_k_stops_the_oracle_and_the_dataset_keeps_training() {
    let lang = |dataset_size| LanguageConfig {
        dataset_size,
        dataset_per_rollout: 16,
        ..LanguageConfig::default()
    };
    // 64 frames per rollout: the oracle stops after the 3rd
    for dataset in [0usize, 200] {
        let mut tr = referential_trainer(Comm::Language, 10, lang(dataset), 192);
        let range = tr
            .learner
            .language
            .as_ref()
            .unwrap()
            .param_range(&tr.learner.params);
        let mut eps = Vec::new();
        let mut sizes = Vec::new();
        for _ in 0..3 {
            tr.train_rollout(&mut eps).unwrap();
            assert!(tr.eps > 0.0);
            sizes.push(tr.learner.dataset.as_ref().map_or(0, |d| d.inserted()));
        }
        let before = tr.learner.params.data.clone();
        for _ in 0..2 {
            tr.train_rollout(&mut eps).unwrap();
            assert_eq!(tr.eps, 0.0, "the oracle has stopped");
        }
        let after = &tr.learner.params.data;
        let changed = |r: std::ops::Range<usize>| before[r.clone()] != after[r];
        assert!(changed(0..range.start), "the agents keep learning");
        let acc = tr.last_accuracy;
        assert!(acc.token_accuracy() >= 0.0 && acc.exact_ratio().is_finite());
        match tr.learner.dataset.as_ref() {
            None => {
                assert_eq!(dataset, 0);
                assert!(!changed(range), "frozen language learner");
            }
            Some(d) => {
                assert!(
                    changed(range),
                    "the dataset keeps training the language learner"
                );
                // 16 expected per rollout, none after the stop
                assert_eq!(d.inserted(), *sizes.last().unwrap());
                assert!((20..=80).contains(&d.inserted()), "{sizes:?}");
                let st = tr.last_update.unwrap();
                assert!(st.capt_loss > 0.0 && st.clip_loss > 0.0);
            }
        }
    }
}

/// With a language dataset (and Frozen-K after half the run), the Language agents still
/// solve the referential game on their own generated messages, and the captioning learned
/// from the buffered examples keeps them exact: ≥ 0.9 of the generated messages equal the
/// oracle's over the last rollouts, long after the oracle stopped.
#[test]
fn language_dataset_with_frozen_k_solves_the_referential_game() {
    let lang = LanguageConfig {
        dataset_size: 2000,
        dataset_per_rollout: 32,
        ..LanguageConfig::default()
    };
    let updates = 120;
    let mut tr = referential_trainer(Comm::Language, updates, lang, 60 * 64);
    let mut last = Vec::new();
    let mut exact = Vec::new();
    for k in 0..updates {
        let mut eps = Vec::new();
        tr.train_rollout(&mut eps).unwrap();
        if k + 5 >= updates {
            last.extend(eps);
            exact.push(tr.last_accuracy.exact_ratio());
        }
    }
    let ret = mean_return(&last);
    let acc = exact.iter().sum::<f64>() / exact.len() as f64;
    eprintln!("language + dataset + frozen-60: return {ret:.3}, exact match {acc:.3}");
    assert_eq!(tr.eps, 0.0);
    assert!(ret >= 0.9, "return {ret}");
    assert!(acc >= 0.9, "exact match {acc}");
}

/// Splitting the agents over the two cores (one tape each, `Mappo::set_agent_parallel`, on by
/// default) gives the one-tape path's floats: three updates of 2 epochs × 2 minibatches, with
/// value normalisation and dynamic weights, end with bit-identical parameters, gradients and
/// statistics either way — No-Comm, Observations, Emergent-Continuous (whose halves exchange
/// the heard message and its gradient), Language and No-Comm+Language (language losses on 50
/// of each minibatch's 240 items, copied to one tape), Oracle (all items) and
/// Oracle+No-Language (a frozen encoder) with 4 predators, No-Comm on `simple_spread`'s 3
/// agents (one on this core, two on the other) with the current-loss weights. On a one-core
/// machine both runs take the one-tape path and this shows nothing.
#[test]
fn agent_parallel_update_matches_the_one_tape_update() {
    let base = MappoConfig {
        hidden: 16,
        n_envs: 6,
        rollout_len: 20,
        epochs: 2,
        minibatches: 2,
        warmup_steps: 0,
        value_norm: true,
        dynamic_weights: true,
        ..MappoConfig::default()
    };
    let small = LanguageConfig {
        batch_size: 50,
        ..LanguageConfig::default()
    };
    let cases = [
        (
            "predator_prey",
            "thesis-9x9",
            Comm::Language,
            base.clone(),
            small.clone(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::NoCommLanguage,
            base.clone(),
            small.clone(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::Oracle,
            base.clone(),
            LanguageConfig::default(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::OracleNoLanguage,
            base.clone(),
            LanguageConfig::default(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::NoComm,
            base.clone(),
            LanguageConfig::default(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::Observations,
            base.clone(),
            LanguageConfig::default(),
        ),
        (
            "predator_prey",
            "thesis-9x9",
            Comm::EmergentContinuous,
            base.clone(),
            LanguageConfig::default(),
        ),
        (
            "simple_spread",
            "v3",
            Comm::NoComm,
            MappoConfig {
                dynamic_weights_current: true,
                ..base.clone()
            },
            LanguageConfig::default(),
        ),
    ];
    for (env, preset, comm, cfg, lang) in cases {
        let run = |parallel: bool| {
            let mut tr = trainer_lang(env, preset, cfg.clone(), comm, lang.clone(), 3);
            tr.learner.set_agent_parallel(parallel);
            let mut eps = Vec::new();
            let mut stats = Vec::new();
            for _ in 0..3 {
                stats.push(tr.train_rollout(&mut eps).unwrap());
            }
            let bits = |v: &[f32]| v.iter().map(|x| x.to_bits()).collect::<Vec<_>>();
            let p = &tr.learner.params;
            (stats, bits(&p.data), bits(&p.grad), eps)
        };
        let (split, one) = (run(true), run(false));
        assert_eq!(split.0, one.0, "{env} {comm:?}: statistics");
        let differ = split.1.iter().zip(&one.1).filter(|(a, b)| a != b).count();
        assert_eq!(differ, 0, "{env} {comm:?}: {differ} parameters differ");
        assert!(split.2 == one.2, "{env} {comm:?}: gradients differ");
        assert!(
            split.2.iter().any(|&g| g != 0),
            "{env} {comm:?}: no gradient"
        );
        assert_eq!(split.3, one.3, "{env} {comm:?}: episodes");
    }
}
