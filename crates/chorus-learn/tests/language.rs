//! The shared language learner (thesis §5.3.3): gradients of the batched captioning, CLIP and
//! encoder paths and of the Gumbel decoder, padding invariance of the encoder, captioning with
//! greedy decoding end to end, CLIP grounding, allocation-free generation, and the broadcast and
//! accuracy helpers.

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use chorus_learn::comm::language::{
    broadcast, broadcast_batch, exact_match, posterior_gumbel, sentence_lengths, token_matches,
    LanguageConfig, LanguageModel, MessageAccuracy, EOS,
};
use chorus_nn::gradcheck::{check, GradCheck};
use chorus_nn::optim::{Adam, AdamConfig, Optimizer};
use chorus_nn::{ParamId, Params, Tape, Var};
use chorus_rng::Rng;

// ------------------------------------------------------------------ allocation counting

struct Counting;

thread_local! {
    static ALLOCS: Cell<usize> = const { Cell::new(0) };
}

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        System.alloc(l)
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        System.dealloc(p, l)
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        System.realloc(p, l, n)
    }
}

/// Counts allocations per thread, so the tests of this file can run in parallel.
#[global_allocator]
static GLOBAL: Counting = Counting;

fn allocs() -> usize {
    ALLOCS.with(|c| c.get())
}

// ------------------------------------------------------------------ helpers

const V: usize = 8;

fn cfg(embed: usize, hidden: usize) -> LanguageConfig {
    LanguageConfig {
        embed_dim: embed,
        hidden,
        ..LanguageConfig::default()
    }
}

fn model(p: &mut Params, c: usize, h: usize, cfg: &LanguageConfig, seed: u64) -> LanguageModel {
    let mut rng = Rng::new(seed);
    LanguageModel::new(p, "lang", V, c, h, cfg, &mut rng).unwrap()
}

fn randn(n: usize, rng: &mut Rng) -> Vec<f32> {
    (0..n).map(|_| rng.normal_f32(0.0, 1.0)).collect()
}

/// A parameter tensor filled with `values`, so the gradient checker also covers inputs.
fn input_param(p: &mut Params, name: &str, dims: &[usize], values: &[f32]) -> ParamId {
    let id = p.add(name, dims);
    p.get_mut(id).copy_from_slice(values);
    id
}

/// `Σ x ⊙ w` for a fixed `w`: a loss that reads every entry of `x` with its own weight.
fn weighted_sum(t: &mut Tape, x: Var, w: &[f32]) -> Var {
    let dims = t.shape(x).dims().to_vec();
    let w = t.input(w, &dims);
    let m = t.mul(x, w);
    t.sum(m)
}

// ------------------------------------------------------------------ 1. gradients

#[test]
fn caption_clip_and_encoder_gradients_check() {
    const C: usize = 4;
    const H: usize = 6;
    const B: usize = 3;
    const L: usize = 5;
    let lc = cfg(3, 5);
    let mut p = Params::new();
    let m = model(&mut p, C, H, &lc, 11);
    let mut rng = Rng::new(5);
    // the inputs whose gradients the callers rely on live in the store too
    let ctx = input_param(&mut p, "ctx", &[B, C], &randn(B * C, &mut rng));
    let joint = input_param(&mut p, "joint", &[B, H], &randn(B * H, &mut rng));
    // oracle messages (captioning targets), variable length, a padding column common to all
    let targets: [u32; B * L] = [2, 3, 1, 0, 0, 1, 0, 0, 0, 0, 4, 5, 6, 1, 0];
    // broadcasts for CLIP and a second batch for a plain encoder loss
    let bc: [u32; B * L] = [2, 4, 1, 0, 0, 1, 0, 0, 0, 0, 5, 6, 7, 2, 1];
    let bc_len = [3, 1, 5];
    // (with a repeated sentence: the grouped encoder encodes it once and adds its gradients)
    let other: [u32; 3 * 4] = [3, 1, 0, 0, 6, 2, 7, 1, 3, 1, 0, 0];
    let other_len = [2, 4, 2];
    let w_other = randn(3 * C, &mut rng);
    let report = check(
        &mut p,
        GradCheck {
            eps: 1e-3,
            max_per_tensor: 24,
            ..GradCheck::default()
        },
        |t, p| {
            let c = t.param(p, ctx);
            let cap = m.caption_loss(t, p, c, &targets, L);
            let j = t.param(p, joint);
            let enc = m.encode_ids(t, p, &bc, &bc_len, L);
            let clip = m.clip_loss(t, p, j, enc);
            let e2 = m.encode_ids(t, p, &other, &other_len, 4);
            let l3 = weighted_sum(t, e2, &w_other);
            let s = t.add(cap, clip);
            t.add(s, l3)
        },
    );
    report.assert_ok("caption + clip + encode_ids");
    // every tensor of the learner (all but the temperature head, which these losses do not
    // use) received a gradient
    let mut t = Tape::new();
    let c = t.param(&p, ctx);
    let cap = m.caption_loss(&mut t, &p, c, &targets, L);
    let j = t.param(&p, joint);
    let enc = m.encode_ids(&mut t, &p, &bc, &bc_len, L);
    let clip = m.clip_loss(&mut t, &p, j, enc);
    let loss = t.add(cap, clip);
    p.zero_grad();
    t.backward(loss, &mut p);
    for info in p.infos() {
        let g = &p.grad[info.offset..info.offset + info.len];
        let used = !info.name.starts_with("lang.decoder.tau");
        assert_eq!(
            g.iter().any(|&x| x != 0.0),
            used,
            "gradient of {}: {g:?}",
            info.name
        );
    }
    assert!(report.checked > 300, "checked only {}", report.checked);
}

#[test]
fn gumbel_decoder_into_encoder_gradients_check() {
    const C: usize = 4;
    const B: usize = 3;
    const T: usize = 4;
    let lc = cfg(3, 5);
    let mut p = Params::new();
    let m = model(&mut p, C, 6, &lc, 12);
    let mut rng = Rng::new(6);
    let ctx_vals: Vec<f32> = randn(B * C, &mut rng).iter().map(|x| x.tanh()).collect();
    let ctx = input_param(&mut p, "ctx", &[B, C], &ctx_vals);
    let w = randn(B * C, &mut rng);
    let lengths = [T; B];
    // the relaxed (soft) samples are smooth in the context: finite differences apply; the
    // Gumbel noise is the same on every evaluation
    let report = check(
        &mut p,
        GradCheck {
            eps: 1e-3,
            max_per_tensor: 24,
            ..GradCheck::default()
        },
        |t, p| {
            let mut noise = Rng::new(77);
            let c = t.param(p, ctx);
            let (tok, _) = m.generate_gumbel_with(t, p, c, T, false, &mut noise);
            let enc = m.encode_onehot(t, p, tok, &lengths);
            weighted_sum(t, enc, &w)
        },
    );
    report.assert_ok("soft Gumbel decoder -> encode_onehot");
    let ctx_grad_checked = report.checked;
    assert!(ctx_grad_checked > 100, "checked only {ctx_grad_checked}");

    // the straight-through version: one-hot word rows (never <SOS> or <EOS>) for T − 1 steps,
    // then EOS; ids = their argmax; a finite, non-zero gradient reaching the context and the
    // temperature head
    let mut t = Tape::new();
    let mut noise = Rng::new(77);
    let c = t.param(&p, ctx);
    let (tok, ids) = m.generate_gumbel(&mut t, &p, c, T, &mut noise);
    assert_eq!(t.shape(tok).dims(), &[T, B, V]);
    assert_eq!(ids.len(), B * T);
    let vals = t.value(tok).to_vec();
    for s in 0..T {
        for b in 0..B {
            let row = &vals[(s * B + b) * V..(s * B + b + 1) * V];
            let id = ids[b * T + s];
            if s == T - 1 {
                assert_eq!(id, EOS, "the last token is EOS");
            } else {
                assert!(id >= 2, "a word, not <SOS>/<EOS>: {id}");
            }
            assert_eq!(row.iter().sum::<f32>(), 1.0);
            assert_eq!(row[id as usize], 1.0);
        }
    }
    let mut lens = Vec::new();
    sentence_lengths(&ids, T, &mut lens);
    assert_eq!(lens, vec![T; B]);
    let enc = m.encode_onehot(&mut t, &p, tok, &lens);
    let loss = weighted_sum(&mut t, enc, &w);
    p.zero_grad();
    t.backward(loss, &mut p);
    let g_ctx = p.grad(ctx);
    assert!(g_ctx.iter().all(|g| g.is_finite()));
    assert!(g_ctx.iter().any(|g| g.abs() > 1e-6), "{g_ctx:?}");
    let g_tau = p.grad(m.dec_tau.weight);
    assert!(g_tau.iter().any(|g| g.abs() > 1e-7), "{g_tau:?}");
}

#[test]
fn rollout_word_sampling_matches_the_straight_through_samples() {
    // the allocation-free sampler the emergent-discrete speakers act with must choose the
    // words the differentiable hard Gumbel decoder chooses for the same noise
    const C: usize = 4;
    const B: usize = 5;
    const T: usize = 4;
    let lc = cfg(3, 5);
    let mut p = Params::new();
    let m = model(&mut p, C, 6, &lc, 12);
    let mut rng = Rng::new(9);
    let ctx_vals: Vec<f32> = randn(B * C, &mut rng).iter().map(|x| x.tanh()).collect();
    let mut greedy = vec![0u32; B * T];
    m.generate_words(&p, &mut Tape::new(), &ctx_vals, T, &mut greedy);
    let mut differs_from_greedy = 0;
    let mut gen_tape = Tape::new();
    let mut sampled = vec![0u32; B * T];
    for seed in 0..20 {
        let mut t = Tape::new();
        let c = t.input(&ctx_vals, &[B, C]);
        let (_, ids) = m.generate_gumbel(&mut t, &p, c, T, &mut Rng::new(seed));
        let mut r = Rng::new(seed);
        let mut logp = [0.0f32; B];
        m.sample_words(
            &p,
            &mut gen_tape,
            &ctx_vals,
            T,
            &mut r,
            Some(&mut logp),
            &mut sampled,
        );
        assert_eq!(sampled, ids, "seed {seed}");
        // the sampler's sentence log-probabilities are the update's, `mappo.message_pg`'s
        // old and new log-probabilities at the same parameters
        let mut t = Tape::new();
        let c = t.input(&ctx_vals, &[B, C]);
        let sp = m.straight_through(&mut t, &p, c, &sampled, T, &mut Rng::new(seed), true);
        let lp = sp.logp.expect("asked for");
        for (b, (&a, &u)) in logp.iter().zip(t.value(lp)).enumerate() {
            assert!(
                a < 0.0 && (a - u).abs() < 1e-5,
                "seed {seed} row {b}: {a} vs {u}"
            );
        }
        // both consumed the same draws
        assert_eq!(r.f64(), {
            let mut q = Rng::new(seed);
            (0..B * V * (T - 1)).for_each(|_| {
                q.f64();
            });
            q.f64()
        });
        differs_from_greedy += usize::from(sampled != greedy);
    }
    assert!(
        differs_from_greedy > 10,
        "{differs_from_greedy} of 20 draws left greedy"
    );
}

// ------------------------------------------------------------------ 2. padding invariance

#[test]
fn grouped_encoder_equals_the_padded_one() {
    const L: usize = 9;
    const B: usize = 80;
    let lc = cfg(4, 7);
    let mut p = Params::new();
    let m = model(&mut p, 5, 6, &lc, 8);
    let mut rng = Rng::new(21);
    // sentences over 3 words, half of them short so that many repeat, garbage past each EOS
    let mut tokens = vec![0u32; B * L];
    let mut lengths = vec![0usize; B];
    for b in 0..B {
        let n = 1 + if rng.below(2) == 0 {
            rng.below(3)
        } else {
            rng.below(L as u64)
        } as usize;
        lengths[b] = n;
        for k in 0..L {
            tokens[b * L + k] = 2 + rng.below(3) as u32;
        }
        tokens[b * L + n - 1] = 1;
    }
    let distinct: std::collections::HashSet<&[u32]> =
        (0..B).map(|b| &tokens[b * L..b * L + lengths[b]]).collect();
    assert!(distinct.len() <= B * 3 / 4, "{} distinct", distinct.len());
    assert!(lengths.iter().any(|&n| n >= 7), "some long sentences");
    let w = randn(B * 5, &mut rng);
    let run = |grouped: bool, p: &mut Params| {
        let mut t = Tape::new();
        let v = if grouped {
            m.encode_ids(&mut t, p, &tokens, &lengths, L)
        } else {
            m.encode_ids_padded(&mut t, p, &tokens, &lengths, L)
        };
        let value = t.value(v).to_vec();
        let loss = weighted_sum(&mut t, v, &w);
        p.zero_grad();
        t.backward(loss, p);
        (value, p.grad.clone())
    };
    let (va, ga) = run(true, &mut p);
    let (vb, gb) = run(false, &mut p);
    assert_eq!(va.len(), B * 5);
    for (k, (x, y)) in va.iter().zip(&vb).enumerate() {
        assert!((x - y).abs() <= 1e-5, "value {k}: {x} vs {y}");
    }
    let mut nonzero = 0;
    for (k, (x, y)) in ga.iter().zip(&gb).enumerate() {
        assert!(
            (x - y).abs() <= 1e-4 * (1.0 + y.abs()),
            "grad {k}: {x} vs {y}"
        );
        nonzero += usize::from(*y != 0.0);
    }
    assert!(
        nonzero > ga.len() / 4,
        "{nonzero} of {} gradients",
        ga.len()
    );
}

#[test]
fn encoding_ignores_padding() {
    let lc = cfg(4, 7);
    let mut p = Params::new();
    let m = model(&mut p, 5, 6, &lc, 3);
    let enc = |tokens: &[u32], lengths: &[usize], l: usize| {
        let mut t = Tape::new();
        let v = m.encode_ids(&mut t, &p, tokens, lengths, l);
        t.value(v).to_vec()
    };
    // the sentence [2, 5, 1] next to a longer one, padded to L = 4 and to L = 9
    let s4: Vec<u32> = vec![2, 5, 1, 0, 6, 7, 3, 1];
    let mut s9 = vec![0u32; 2 * 9];
    s9[..3].copy_from_slice(&[2, 5, 1]);
    s9[9..13].copy_from_slice(&[6, 7, 3, 1]);
    let a = enc(&s4, &[3, 4], 4);
    let b = enc(&s9, &[3, 4], 9);
    for (x, y) in a.iter().zip(&b) {
        assert!((x - y).abs() <= 1e-6, "{a:?} vs {b:?}");
    }
    // garbage in the padding changes nothing either
    let mut g9 = s9.clone();
    for k in [3, 4, 8, 13, 17] {
        g9[k] = 7;
    }
    let c = enc(&g9, &[3, 4], 9);
    assert_eq!(b, c);
    // and the sentence alone gives the same row
    let alone = enc(&[2, 5, 1, 4, 4, 4], &[3], 6);
    for (x, y) in alone.iter().zip(&a[..5]) {
        assert!((x - y).abs() <= 1e-6);
    }
    // the differentiable path agrees with the id path on one-hot rows
    let mut t = Tape::new();
    let mut oh = vec![0f32; 9 * 2 * V];
    for s in 0..9 {
        for r in 0..2 {
            oh[(s * 2 + r) * V + g9[r * 9 + s] as usize] = 1.0;
        }
    }
    let x = t.input(&oh, &[9, 2, V]);
    let v = m.encode_onehot(&mut t, &p, x, &[3, 4]);
    for (x, y) in t.value(v).iter().zip(&b) {
        assert!((x - y).abs() <= 1e-5);
    }
}

// ------------------------------------------------------------------ 3. captioning + greedy

#[test]
fn captioning_then_greedy_decoding_reproduces_the_targets() {
    const C: usize = 8;
    const B: usize = 3;
    const L: usize = 7;
    let lc = cfg(4, 8);
    let mut p = Params::new();
    let m = model(&mut p, C, 6, &lc, 21);
    let mut rng = Rng::new(8);
    let ctx: Vec<f32> = randn(B * C, &mut rng).iter().map(|x| x.tanh()).collect();
    #[rustfmt::skip]
    let targets: [u32; B * L] = [
        2, 4, 1, 0, 0, 0, 0,
        3, 1, 0, 0, 0, 0, 0,
        5, 6, 7, 2, 4, 3, 1,
    ];
    let mut opt = Adam::new(
        p.len(),
        AdamConfig {
            lr: 0.03,
            ..AdamConfig::default()
        },
    )
    .unwrap();
    let mut t = Tape::new();
    let mut first = f32::NAN;
    let mut last = f32::NAN;
    for it in 0..300 {
        t.reset();
        let c = t.input(&ctx, &[B, C]);
        let loss = m.caption_loss(&mut t, &p, c, &targets, L);
        last = t.value(loss)[0];
        if it == 0 {
            first = last;
        }
        p.zero_grad();
        t.backward(loss, &mut p);
        opt.step_params(&mut p);
    }
    assert!(last < 0.02 * first, "caption loss {first} -> {last}");
    let mut out = [9u32; B * L];
    m.generate(&p, &mut t, &ctx, L, &mut out);
    assert_eq!(out, targets);
    // a longer budget only adds zeros; a shorter one truncates
    let mut out9 = [9u32; B * 9];
    m.generate(&p, &mut t, &ctx, 9, &mut out9);
    for b in 0..B {
        assert_eq!(&out9[b * 9..b * 9 + L], &targets[b * L..(b + 1) * L]);
        assert_eq!(&out9[b * 9 + L..(b + 1) * 9], &[0, 0]);
    }
    let mut out2 = [9u32; B * 2];
    m.generate(&p, &mut t, &ctx, 2, &mut out2);
    assert_eq!(out2, [2, 4, 3, 1, 5, 6]);
    let mut acc = MessageAccuracy::default();
    acc.add(&out, &targets, L);
    assert_eq!((acc.exact_ratio(), acc.token_accuracy()), (1.0, 1.0));
}

#[test]
fn generation_allocates_nothing_once_warm() {
    const C: usize = 16;
    const B: usize = 40;
    let lc = cfg(4, 16);
    let mut p = Params::new();
    let m = model(&mut p, C, 8, &lc, 4);
    let mut rng = Rng::new(2);
    let ctx = randn(B * C, &mut rng);
    let mut out = vec![0u32; B * 7];
    let mut t = Tape::new();
    m.generate(&p, &mut t, &ctx, 7, &mut out);
    let before = allocs();
    for _ in 0..5 {
        m.generate(&p, &mut t, &ctx, 7, &mut out);
    }
    let n = allocs() - before;
    if chorus_nn::blas::allocation_free() {
        assert_eq!(n, 0, "allocations in warm generate");
    } else {
        // matrixmultiply's packing buffers (a generous bound of 8 per token per call; not
        // measured: no CPU without AVX2 has run this)
        assert!(n <= 5 * 7 * 8, "{n} allocations in warm generate");
    }
}

#[test]
fn grouped_encoding_allocates_nothing_once_warm() {
    let lc = cfg(4, 7);
    let mut p = Params::new();
    let m = model(&mut p, 5, 6, &lc, 3);
    // lengths 3, 4, 3 (a repeat) and 1
    let tokens: Vec<u32> = vec![2, 5, 1, 0, 6, 7, 3, 1, 2, 5, 1, 0, 1, 0, 0, 0];
    let lengths = [3, 4, 3, 1];
    let mut t = Tape::new();
    m.encode_ids(&mut t, &p, &tokens, &lengths, 4);
    let before = allocs();
    for _ in 0..5 {
        t.reset();
        let v = m.encode_ids(&mut t, &p, &tokens, &lengths, 4);
        assert_eq!(t.shape(v).dims(), &[4, 5]);
    }
    assert_eq!(allocs() - before, 0, "allocations in warm encode_ids");
}

// ------------------------------------------------------------------ 4. CLIP

/// Trains the encoder and the CLIP observation encoder on 4 (joint encoding, sentence) pairs;
/// returns (initial loss, final loss, final similarity argmax of each row).
fn train_clip(temperature: f32, steps: usize) -> (f32, f32, Vec<usize>) {
    const C: usize = 6;
    const H: usize = 8;
    const N: usize = 4;
    const L: usize = 4;
    let lc = LanguageConfig {
        temperature,
        ..cfg(4, 12)
    };
    let mut p = Params::new();
    let m = model(&mut p, C, H, &lc, 31);
    let mut rng = Rng::new(9);
    let joint = randn(N * H, &mut rng);
    #[rustfmt::skip]
    let sentences: [u32; N * L] = [
        2, 4, 1, 0,
        2, 5, 1, 0,
        1, 0, 0, 0,
        2, 3, 2, 1,
    ];
    let lengths = [3, 3, 1, 4];
    let mut opt = Adam::new(p.len(), lc.adam()).unwrap();
    let mut t = Tape::new();
    let (mut first, mut last) = (f32::NAN, f32::NAN);
    for it in 0..steps {
        t.reset();
        let j = t.input(&joint, &[N, H]);
        let e = m.encode_ids(&mut t, &p, &sentences, &lengths, L);
        let loss = m.clip_loss(&mut t, &p, j, e);
        last = t.value(loss)[0];
        if it == 0 {
            first = last;
        }
        p.zero_grad();
        t.backward(loss, &mut p);
        opt.step_params(&mut p);
    }
    t.reset();
    let j = t.input(&joint, &[N, H]);
    let v = m.clip_obs.forward(&mut t, &p, j);
    let e = m.encode_ids(&mut t, &p, &sentences, &lengths, L);
    let sim = t.cosine_matrix(v, e);
    let sim = t.value(sim).to_vec();
    let best = (0..N)
        .map(|r| {
            let row = &sim[r * N..(r + 1) * N];
            (0..N).max_by(|&a, &b| row[a].total_cmp(&row[b])).unwrap()
        })
        .collect();
    (first, last, best)
}

#[test]
fn clip_grounds_each_sentence_on_its_own_observation() {
    // A temperature of 5 lets the loss fall far: below 20% of its start.
    let (first, last, best) = train_clip(5.0, 150);
    assert!(last < 0.2 * first, "CLIP loss {first} -> {last}");
    assert_eq!(best, vec![0, 1, 2, 3]);
    // With the authors' fixed temperature 1 the cosine logits lie in [-1, 1], so 4 pairs
    // cannot do better than the regular simplex (diagonal 1, off-diagonal -1/3):
    // -ln(e / (e + 3 e^(-1/3))) = 0.583. The loss gets close to that floor.
    let floor = -(1f32.exp() / (1f32.exp() + 3.0 * (-1f32 / 3.0).exp())).ln();
    let (first, last, best) = train_clip(1.0, 150);
    assert!(first > 1.0, "{first}");
    assert!(
        last < floor + 0.05,
        "CLIP loss {first} -> {last} (floor {floor})"
    );
    assert_eq!(best, vec![0, 1, 2, 3]);
}

// ------------------------------------------------------------------ 5. helpers and config

#[test]
fn broadcasts_lengths_and_accuracy_on_hand_written_cases() {
    let mut out = vec![99];
    let msgs = [2, 4, 1, 0, 0, 0, 0, 1, 0, 0, 0, 0, 0, 0];
    assert_eq!(broadcast(&msgs, 7, &mut out), 3);
    assert_eq!(out, [99, 2, 4, 1]);
    out.clear();
    let msgs = [1, 0, 0, 3, 5, 1, 6, 1, 0, 2, 7, 4];
    assert_eq!(broadcast(&msgs, 3, &mut out), 7);
    assert_eq!(out, [3, 5, 6, 2, 7, 4, 1]);
    out.clear();
    assert_eq!(broadcast(&[1, 0, 1, 0], 2, &mut out), 1);
    assert_eq!(out, [EOS]);

    // a batch of two items with two agents each
    let (mut tokens, mut lengths) = (vec![5], vec![5]);
    let batch = [2, 1, 0, 3, 4, 1, /* item 2 */ 1, 0, 0, 1, 0, 0];
    assert_eq!(broadcast_batch(&batch, 2, 3, &mut tokens, &mut lengths), 4);
    assert_eq!(tokens, [2, 3, 4, 1, 1, 0, 0, 0]);
    assert_eq!(lengths, [4, 1]);

    let mut lens = vec![7];
    sentence_lengths(&[2, 4, 1, 0, 1, 0, 0, 0, 3, 3, 3, 3], 4, &mut lens);
    assert_eq!(lens, [3, 1, 4]);

    assert!(exact_match(&[2, 4, 1, 0], &[2, 4, 1, 0]));
    assert!(!exact_match(&[2, 4, 1, 0], &[2, 4, 1, 5]));
    assert!(!exact_match(&[2, 4, 1], &[2, 4, 1, 0]));
    // oracle [2, 4, 1, 0]: three non-padding positions
    assert_eq!(token_matches(&[2, 4, 1, 0], &[2, 4, 1, 0]), (3, 3));
    assert_eq!(token_matches(&[2, 5, 1, 0], &[2, 4, 1, 0]), (2, 3));
    assert_eq!(token_matches(&[1, 0, 0, 0], &[2, 4, 1, 0]), (0, 3));
    assert_eq!(token_matches(&[2], &[2, 4, 1, 0]), (1, 3));
    let mut acc = MessageAccuracy::default();
    acc.add(&[2, 4, 1, 0, 3, 1, 0, 0], &[2, 4, 1, 0, 3, 3, 1, 0], 4);
    assert_eq!(acc.messages, 2);
    assert_eq!(acc.exact, 1);
    assert_eq!((acc.correct, acc.tokens), (4, 6));
    assert_eq!(acc.exact_ratio(), 0.5);
    assert!((acc.token_accuracy() - 4.0 / 6.0).abs() < 1e-12);
    assert_eq!(MessageAccuracy::default().token_accuracy(), 0.0);
}

#[test]
fn config_defaults_validation_and_serde() {
    let d = LanguageConfig::default();
    assert_eq!(d.embed_dim, 4);
    assert_eq!(d.hidden, 64);
    assert_eq!(d.temperature, 1.0);
    assert_eq!(d.lr, 0.007);
    assert_eq!(d.batch_size, 1024);
    assert_eq!(d.capt_weight, 1.0);
    assert!(d.validate().is_ok());
    assert_eq!(d.adam().lr, 0.007);
    assert_eq!(d.adam().eps, 1e-8);
    let bad = [
        LanguageConfig {
            embed_dim: 0,
            ..d.clone()
        },
        LanguageConfig {
            hidden: 0,
            ..d.clone()
        },
        LanguageConfig {
            batch_size: 0,
            ..d.clone()
        },
        LanguageConfig {
            lr: 0.0,
            ..d.clone()
        },
        LanguageConfig {
            lr: f64::NAN,
            ..d.clone()
        },
        LanguageConfig {
            temperature: -1.0,
            ..d.clone()
        },
        LanguageConfig {
            capt_weight: -0.5,
            ..d.clone()
        },
    ];
    for b in &bad {
        let e = b.validate().unwrap_err();
        assert!(e.starts_with("language."), "{e}");
        let mut p = Params::new();
        assert!(LanguageModel::new(&mut p, "l", V, 4, 4, b, &mut Rng::new(1)).is_err());
    }
    let mut p = Params::new();
    assert!(LanguageModel::new(&mut p, "l", 2, 4, 4, &d, &mut Rng::new(1)).is_err());
    assert!(LanguageModel::new(&mut p, "l", V, 0, 4, &d, &mut Rng::new(1)).is_err());

    let c: LanguageConfig = serde_json::from_str(r#"{"hidden": 256, "lr": 0.001}"#).unwrap();
    assert_eq!(c.hidden, 256);
    assert_eq!(c.embed_dim, 4);
    assert!(serde_json::from_str::<LanguageConfig>(r#"{"hiden": 2}"#).is_err());
    let back: LanguageConfig = serde_json::from_str(&serde_json::to_string(&c).unwrap()).unwrap();
    assert_eq!(back, c);

    // the learner's tensors are one contiguous range of the store, after what was there
    let mut p = Params::new();
    p.add("before", &[3]);
    let m = LanguageModel::new(&mut p, "lang", V, 4, 5, &d, &mut Rng::new(1)).unwrap();
    p.add("after", &[2]);
    assert_eq!(m.param_range(&p), 3..p.len() - 2);
}

// ------------------------------------------------------------------ emergent-discrete update

/// The update's straight-through rows reproduce the sent words exactly (and EOS last), and
/// their conditional Gumbel noise really is conditional: `argmax(logits + g)` is the sent
/// word on every draw, masked logits included, and the perturbed maximum has the mean of a
/// `Gumbel(logsumexp(logits))`, `logsumexp + γ` (Euler's constant), within 0.02 over 20,000
/// draws (its standard error is 0.009).
#[test]
fn straight_through_rows_and_conditional_gumbel_noise() {
    const C: usize = 4;
    const B: usize = 3;
    const T: usize = 4;
    let lc = cfg(3, 5);
    let mut p = Params::new();
    let m = model(&mut p, C, 6, &lc, 12);
    let mut rng = Rng::new(3);
    let ctx_vals = randn(B * C, &mut rng);
    let ctx = input_param(&mut p, "ctx", &[B, C], &ctx_vals);
    #[rustfmt::skip]
    let sent: [u32; B * T] = [
        2, 7, 3, EOS,
        5, 5, 5, EOS,
        7, 2, 6, EOS,
    ];
    let mut t = Tape::new();
    let c = t.param(&p, ctx);
    let sp = m.straight_through(&mut t, &p, c, &sent, T, &mut rng, false);
    let rows = sp.tokens;
    assert_eq!(t.shape(rows).dims(), &[T, B, V]);
    let vals = t.value(rows).to_vec();
    for s in 0..T {
        for b in 0..B {
            let row = &vals[(s * B + b) * V..(s * B + b + 1) * V];
            for (j, &x) in row.iter().enumerate() {
                let want = if j == sent[b * T + s] as usize {
                    1.0
                } else {
                    0.0
                };
                assert!((x - want).abs() < 1e-6, "step {s} row {b}: {row:?}");
            }
        }
    }
    let w = randn(T * B * V, &mut rng);
    let loss = weighted_sum(&mut t, rows, &w);
    p.zero_grad();
    t.backward(loss, &mut p);
    assert!(p.grad(ctx).iter().any(|g| g.abs() > 1e-7));
    assert!(p.grad(m.dec_tau.weight).iter().any(|g| g.abs() > 1e-7));

    let logits = [0.3f32, -1e4, 1.2, -0.7, 2.0, -1e4];
    let lse = {
        let mx = 2.0f64;
        mx + logits
            .iter()
            .map(|&x| (x as f64 - mx).exp())
            .sum::<f64>()
            .ln()
    };
    let mut g = [0.0f32; 6];
    let mut mean_max = 0.0;
    let n = 20_000;
    for d in 0..n {
        let k = [0, 2, 3, 4][d % 4];
        posterior_gumbel(&logits, k, &mut rng, &mut g);
        let x: Vec<f64> = logits
            .iter()
            .zip(&g)
            .map(|(&a, &b)| a as f64 + b as f64)
            .collect();
        assert!(x.iter().all(|v| v.is_finite()));
        let best = (0..6).max_by(|&a, &b| x[a].total_cmp(&x[b])).unwrap();
        assert_eq!(best, k, "draw {d}: {x:?}");
        mean_max += x[k] / n as f64;
    }
    let euler = 0.577_215_664_9;
    assert!(
        (mean_max - (lse + euler)).abs() < 0.02,
        "{mean_max} vs {}",
        lse + euler
    );
}
