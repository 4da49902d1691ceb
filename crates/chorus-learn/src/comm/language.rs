//! The language learner of the language-augmented agents (thesis §5.3.3, Fig. B.2; seed-code
//! §2.4 "Language learner"): one shared embedding, a language encoder that turns a received
//! broadcast into a context vector, the CLIP observation encoder that grounds it (eq. 5.1–5.4),
//! and a decoder that describes an agent's communication context in words (captioning,
//! eq. 5.5), greedily or through a straight-through Gumbel-softmax.
//!
//! One [`LanguageModel`] is shared by all agents, as in the authors' code. Every method works
//! on a whole batch of padded sentences at once: the GRU unrolls over time-major `[L, B, E]`
//! tensors and each sentence's encoding is read at its own last valid step, so padding never
//! influences a result (the encoder goes further: one unroll per sentence length over the
//! distinct sentences only). (The authors embed every sentence separately; on their update that is
//! 92% of the time, seed-code §6.)
//!
//! Token conventions (the authors' `OneHotEncoder`): id 0 is both `<SOS>` and padding, id 1 is
//! `<EOS>`, words follow. Stored messages are `ids…, EOS, 0, 0, …`.
//!
//! The helpers at the end build broadcasts (each agent's words in agent order plus one final
//! EOS, the input of the language encoder) and measure message accuracy.

use std::cell::RefCell;
use std::ops::Range;

use chorus_nn::layers::{Embedding, Gru, LayerNorm, Linear, LnMlp, WeightInit};
use chorus_nn::optim::AdamConfig;
use chorus_nn::tape::gumbel_noise;
use chorus_nn::{Act, Ids, ParamId, Params, Tape, Var};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

/// Start-of-sentence token: the decoder's first input.
pub const SOS: u32 = 0;
/// End-of-sentence token.
pub const EOS: u32 = 1;
/// Padding id (the same id as [`SOS`], as in the authors' vocabulary; targets equal to it are
/// ignored by the captioning loss).
pub const PAD: u32 = 0;

/// Hyper-parameters of the language learner (thesis Table B.1, seed-code §2.4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LanguageConfig {
    /// Token embedding size, shared by encoder and decoder (default 4: Table B.1 and the
    /// code's `lang_embed_dim`).
    pub embed_dim: usize,
    /// Hidden size of the language encoder's GRU (default 64: the code's `lang_hidden_dim`;
    /// its only training script uses 256, the thesis gives none).
    pub hidden: usize,
    /// CLIP temperature multiplying the cosine similarities (default 1.0: the code's
    /// `lang_temp`, fixed, not learned).
    pub temperature: f32,
    /// Adam learning rate of all language-learner parameters, eps 1e-8, no gradient clipping
    /// (default 0.007: Table B.1 and the script's `lang_lr`, 10× the RL rate).
    pub lr: f64,
    /// Items sampled (without replacement) per minibatch for the language losses (default
    /// 1024: Table B.1 and the script's `lang_batch_size`; the code default is 256).
    pub batch_size: usize,
    /// Initial weight of the captioning loss before dynamic weighting (default 1.0: the
    /// script's `lang_capt_loss_weight`).
    pub capt_weight: f64,
    /// Weight of the CLIP loss without dynamic weighting (default 1.0; 0 leaves only the RL
    /// gradient on the language encoder, for wiring checks).
    pub clip_weight: f64,
    /// Language examples (environment steps) kept across updates for the language losses
    /// (thesis §5.6.2, its proposed improvement; default 0: off, the thesis' agents train them
    /// on the latest rollout only). With a dataset the losses train on `batch_size` items of
    /// it, and go on after `algo.language_stop_after`.
    pub dataset_size: usize,
    /// Examples added to the dataset per rollout, at random steps and environments (default
    /// 256: with 4 agents, the 1024 items of one language batch).
    pub dataset_per_rollout: usize,
}

impl Default for LanguageConfig {
    fn default() -> Self {
        LanguageConfig {
            embed_dim: 4,
            hidden: 64,
            temperature: 1.0,
            lr: 0.007,
            batch_size: 1024,
            capt_weight: 1.0,
            clip_weight: 1.0,
            dataset_size: 0,
            dataset_per_rollout: 256,
        }
    }
}

impl LanguageConfig {
    /// Rejects zero sizes, a non-positive or non-finite learning rate or temperature and a
    /// negative or non-finite captioning weight (these come from user configs).
    pub fn validate(&self) -> Result<(), String> {
        for (name, v) in [
            ("embed_dim", self.embed_dim),
            ("hidden", self.hidden),
            ("batch_size", self.batch_size),
            ("dataset_per_rollout", self.dataset_per_rollout),
        ] {
            if v == 0 {
                return Err(format!("language.{name} = 0: must be at least 1"));
            }
        }
        for (name, v, most) in [
            ("embed_dim", self.embed_dim, crate::MAX_WIDTH),
            ("hidden", self.hidden, crate::MAX_WIDTH),
            ("batch_size", self.batch_size, 1 << 20),
            ("dataset_per_rollout", self.dataset_per_rollout, 1 << 20),
            ("dataset_size", self.dataset_size, 1 << 22),
        ] {
            if v > most {
                return Err(format!("language.{name} = {v}: at most {most}"));
            }
        }
        if !(self.lr.is_finite() && self.lr > 0.0) {
            return Err(format!("language.lr = {}: must be > 0", self.lr));
        }
        if !(self.temperature.is_finite() && self.temperature > 0.0) {
            return Err(format!(
                "language.temperature = {}: must be > 0",
                self.temperature
            ));
        }
        if !(self.clip_weight.is_finite() && self.clip_weight >= 0.0) {
            return Err(format!(
                "language.clip_weight = {}: must be >= 0",
                self.clip_weight
            ));
        }
        if !(self.capt_weight.is_finite() && self.capt_weight >= 0.0) {
            return Err(format!(
                "language.capt_weight = {}: must be >= 0",
                self.capt_weight
            ));
        }
        Ok(())
    }

    /// The optimiser of the language learner: Adam with [`LanguageConfig::lr`] and eps 1e-8
    /// (the authors' `lang_lr`; torch's default eps, unlike the RL optimisers' 1e-5).
    pub fn adam(&self) -> AdamConfig {
        AdamConfig {
            lr: self.lr,
            eps: 1e-8,
            ..AdamConfig::default()
        }
    }
}

thread_local! {
    /// Reused staging buffer for id lists handed to [`Tape::ids`] (transposed tokens, gather
    /// indices), so that recording a batch allocates nothing once warm.
    static ID_SCRATCH: RefCell<Vec<u32>> = const { RefCell::new(Vec::new()) };
    static PACK_SCRATCH: RefCell<Pack> = const {
        RefCell::new(Pack {
            order: Vec::new(),
            map: Vec::new(),
            parts: Vec::new(),
        })
    };
    /// Reused staging buffer for constant float inputs (masks, one-hot rows).
    static F32_SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// How [`LanguageModel::greedy`] picks each token.
enum Decode<'r> {
    /// The argmax over the whole vocabulary; a sentence ends at its first EOS.
    Free,
    /// The argmax over the words (no `<SOS>`/`<EOS>`), `l − 1` of them, then EOS.
    Words,
    /// As `Words`, each word the argmax of its logits plus Gumbel noise drawn from the RNG;
    /// with `Some(lp)`, `lp: [B]` receives each sentence's log-probability under the word
    /// softmax (the sum over its words).
    SampledWords(&'r mut Rng, Option<&'r mut [f32]>),
}

/// What [`LanguageModel::straight_through`] records for a batch of sent sentences.
#[derive(Clone, Copy, Debug)]
pub struct Spoken {
    /// The straight-through word rows `[l, B, V]`, time-major, the last a constant EOS.
    pub tokens: Var,
    /// Each sentence's log-probability under the word softmax, `[B]` (when asked for).
    pub logp: Option<Var>,
    /// The sum of each sentence's word entropies (given the words before), `[B]` (when asked
    /// for).
    pub entropy: Option<Var>,
}

/// Scratch of [`LanguageModel::encode_ids`], kept per thread so that encoding allocates
/// nothing once warm.
struct Pack {
    order: Vec<u32>,
    map: Vec<u32>,
    parts: Vec<Var>,
}

/// Stores the ids `f(0), …, f(n − 1)` on the tape.
fn push_ids(t: &mut Tape, n: usize, f: impl FnMut(usize) -> u32) -> Ids {
    ID_SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        s.clear();
        s.extend((0..n).map(f));
        t.ids(&s)
    })
}

/// The decoder's parameters as tape leaves, recorded once per unroll instead of once per step.
struct DecoderLeaves {
    emb: Var,
    w_ih: Var,
    w_hh: Var,
    b_ih: Var,
    b_hh: Var,
    out_w: Var,
    out_b: Option<Var>,
}

/// The language learner shared by all agents: embedding, language encoder, CLIP observation
/// encoder and decoder (with the temperature head of the Gumbel variant). All tensors are
/// registered consecutively under `{name}.*`, so one optimiser can step
/// [`LanguageModel::param_range`].
#[derive(Clone, Debug)]
pub struct LanguageModel {
    /// `[V, E]` token embedding, shared by encoder and decoder (`N(0, 1)` init).
    pub embedding: Embedding,
    /// Language-encoder GRU `E → hidden` (orthogonal gain 1, zero biases), zero initial state.
    pub enc_gru: Gru,
    /// `hidden → C` projection of the encoder's last valid state.
    pub enc_out: Linear,
    /// Layer norm of the sentence encoding (authors' `GRUEncoder`).
    pub enc_norm: LayerNorm,
    /// The CLIP "visual" encoder `V` of eq. 5.1: the MAPPO LN-MLP `H → C` (hidden `H`, one
    /// extra hidden layer), applied to the critic's joint-observation encoding.
    pub clip_obs: LnMlp,
    /// Decoder GRU `E → C` (orthogonal gain 1, zero biases); its initial state is the agent's
    /// communication context.
    pub dec_gru: Gru,
    /// `C → V` output layer, followed by log-softmax.
    pub dec_out: Linear,
    /// `C → 1` temperature head of the Gumbel decoder, `τ = 1/(softplus(·) + 0.5)`; registered
    /// always (so checkpoints share one layout), used only by
    /// [`LanguageModel::generate_gumbel`].
    pub dec_tau: Linear,
    /// Vocabulary size V (`<SOS>`, `<EOS>` and the words).
    pub vocab: usize,
    /// Context dimension C.
    pub context_dim: usize,
    /// Agent hidden size H (input of [`LanguageModel::clip_obs`]).
    pub agent_hidden: usize,
    /// The hyper-parameters it was built with.
    pub cfg: LanguageConfig,
    first: ParamId,
    last: ParamId,
}

impl LanguageModel {
    /// Registers and initialises the language learner in `p` under `{name}.*` (the init of the
    /// authors' code: orthogonal GRUs with gain 1, LN-MLP with gain √2, `N(0, 1)` embeddings;
    /// the plain linear layers get orthogonal gain 1 with zero bias). Fails on an invalid
    /// config, a vocabulary without room for `<SOS>`/`<EOS>` and a word, or zero sizes.
    pub fn new(
        p: &mut Params,
        name: &str,
        vocab: usize,
        context_dim: usize,
        agent_hidden: usize,
        cfg: &LanguageConfig,
        rng: &mut Rng,
    ) -> Result<LanguageModel, String> {
        cfg.validate()?;
        if vocab < 3 {
            return Err(format!(
                "language vocabulary of {vocab} tokens: needs <SOS>, <EOS> and at least one word"
            ));
        }
        if context_dim == 0 || agent_hidden == 0 {
            return Err(format!(
                "language model: context_dim {context_dim} and agent hidden {agent_hidden} \
                 must be at least 1"
            ));
        }
        let (e, c) = (cfg.embed_dim, context_dim);
        let o1 = WeightInit::Orthogonal(1.0);
        let first = ParamId(p.infos().len());
        let embedding = Embedding::new(p, &format!("{name}.embedding"), vocab, e, rng);
        let enc_gru = Gru::new(p, &format!("{name}.encoder.gru"), e, cfg.hidden, o1, rng);
        let enc_out = Linear::new(
            p,
            &format!("{name}.encoder.out"),
            cfg.hidden,
            c,
            true,
            o1,
            rng,
        );
        let enc_norm = LayerNorm::new(p, &format!("{name}.encoder.norm"), c);
        let clip_obs = LnMlp::new(
            p,
            &format!("{name}.clip_obs"),
            agent_hidden,
            agent_hidden,
            c,
            1,
            Act::None,
            rng,
        );
        let dec_gru = Gru::new(p, &format!("{name}.decoder.gru"), e, c, o1, rng);
        let dec_out = Linear::new(p, &format!("{name}.decoder.out"), c, vocab, true, o1, rng);
        let dec_tau = Linear::new(p, &format!("{name}.decoder.tau"), c, 1, true, o1, rng);
        let last = ParamId(p.infos().len() - 1);
        Ok(LanguageModel {
            embedding,
            enc_gru,
            enc_out,
            enc_norm,
            clip_obs,
            dec_gru,
            dec_out,
            dec_tau,
            vocab,
            context_dim,
            agent_hidden,
            cfg: cfg.clone(),
            first,
            last,
        })
    }

    /// The contiguous slice of [`Params::data`] holding every language-learner tensor: what the
    /// language optimiser ([`LanguageConfig::adam`]) steps.
    pub fn param_range(&self, p: &Params) -> Range<usize> {
        p.range(self.first, self.last)
    }

    /// Encodes padded token sentences `tokens: [B, l]` (row-major, each row `ids…, EOS, 0…`)
    /// of `lengths[b] ≥ 1` tokens (EOS included) into `[B, C]`: embedding → GRU from zeros →
    /// the state after each sentence's last token → Linear → LayerNorm (the authors' packed
    /// `GRUEncoder`). Tokens past a sentence's length are never read.
    ///
    /// Each distinct sentence is encoded once, and the sentences of one length share one GRU
    /// unroll of exactly that length; the rows are then gathered back to the batch's order
    /// (gradients of repeated sentences add up there). A rollout's broadcasts repeat often and
    /// are mostly far shorter than the longest, so this records a fraction of the padded
    /// batch's work and memory ([`LanguageModel::encode_ids_padded`] is the same function,
    /// unrolled over the whole padded batch; they agree within 1e-5 on values and 1e-4·(1 + |g|) on gradients in
    /// `tests/language.rs`).
    pub fn encode_ids(
        &self,
        t: &mut Tape,
        p: &Params,
        tokens: &[u32],
        lengths: &[usize],
        l: usize,
    ) -> Var {
        let b = lengths.len();
        check_id_batch(tokens, lengths, l);
        let (e, hd) = (self.cfg.embed_dim, self.cfg.hidden);
        PACK_SCRATCH.with(|s| {
            let mut s = s.borrow_mut();
            let Pack { order, map, parts } = &mut *s;
            let sent = |r: u32| &tokens[r as usize * l..r as usize * l + lengths[r as usize]];
            // the rows sorted longest first, equal sentences adjacent
            order.clear();
            order.extend(0..b as u32);
            order.sort_unstable_by(|&x, &y| {
                lengths[y as usize]
                    .cmp(&lengths[x as usize])
                    .then_with(|| sent(x).cmp(sent(y)))
            });
            // order[..u]: one row per distinct sentence; map[row]: its distinct sentence
            map.clear();
            map.resize(b, 0);
            let mut u = 0;
            for k in 0..b {
                let r = order[k];
                if u == 0 || sent(order[u - 1]) != sent(r) {
                    order[u] = r;
                    u += 1;
                }
                map[r as usize] = (u - 1) as u32;
            }
            // one unroll per length, longest first
            parts.clear();
            let mut i0 = 0;
            while i0 < u {
                let len = lengths[order[i0] as usize];
                let mut i1 = i0 + 1;
                while i1 < u && lengths[order[i1] as usize] == len {
                    i1 += 1;
                }
                let n = i1 - i0;
                // time-major: step s of the group's sentence j at s·n + j
                let group = &order[i0..i1];
                let ids = push_ids(t, len * n, |k| tokens[group[k % n] as usize * l + k / n]);
                let x = self.embedding.forward(t, p, ids);
                let x = t.reshape(x, &[len, n, e]);
                let h0 = t.full(&[n, hd], 0.0);
                let hs = self.enc_gru.forward(t, p, x, h0, None);
                let last = t.rows(hs, len - 1, len);
                parts.push(t.reshape(last, &[n, hd]));
                i0 = i1;
            }
            let h = if parts.len() == 1 {
                parts[0]
            } else {
                t.concat_rows(parts)
            };
            let y = self.enc_out.forward(t, p, h, Act::None);
            let y = self.enc_norm.forward(t, p, y);
            let back = t.ids(map);
            t.gather_rows(y, back)
        })
    }

    /// [`LanguageModel::encode_ids`] as one GRU unroll over the whole padded batch `[lm, B]`
    /// (`lm` the longest sentence), each sentence's state read at its own last token: the
    /// straightforward form, kept as the reference the grouped one is tested against.
    pub fn encode_ids_padded(
        &self,
        t: &mut Tape,
        p: &Params,
        tokens: &[u32],
        lengths: &[usize],
        l: usize,
    ) -> Var {
        let b = lengths.len();
        let lm = check_id_batch(tokens, lengths, l);
        // time-major ids: step s of sentence r at s·B + r
        let ids = push_ids(t, lm * b, |k| tokens[(k % b) * l + k / b]);
        let x = self.embedding.forward(t, p, ids);
        let x = t.reshape(x, &[lm, b, self.cfg.embed_dim]);
        self.encode_steps(t, p, x, lengths)
    }

    /// [`LanguageModel::encode_ids`] for differentiable tokens `onehot: [L, B, V]` (time-major
    /// one-hot or soft rows, e.g. from [`LanguageModel::generate_gumbel`]), embedded by
    /// `onehot · table` so that gradients reach the tokens and through them the speaker. Rows
    /// past `lengths[b]` do not influence sentence `b`.
    pub fn encode_onehot(&self, t: &mut Tape, p: &Params, onehot: Var, lengths: &[usize]) -> Var {
        let s = t.shape(onehot);
        let d = s.dims();
        assert!(
            d.len() == 3 && d[1] == lengths.len() && d[2] == self.vocab,
            "encode_onehot: tokens must be [L, B, V] with B = {} and V = {}, got {d:?}",
            lengths.len(),
            self.vocab
        );
        let (l, b) = (d[0], d[1]);
        assert!(b > 0, "encode_onehot: empty batch");
        let lm = check_lengths(lengths, l, "encode_onehot");
        let x = t.rows(onehot, 0, lm);
        let x = t.reshape(x, &[lm * b, self.vocab]);
        let x = self.embedding.forward_onehot(t, p, x);
        let x = t.reshape(x, &[lm, b, self.cfg.embed_dim]);
        self.encode_steps(t, p, x, lengths)
    }

    /// The shared tail of the encoders: GRU over embedded `x: [L, B, E]`, pick each sentence's
    /// last valid state, project and normalise.
    fn encode_steps(&self, t: &mut Tape, p: &Params, x: Var, lengths: &[usize]) -> Var {
        let (lm, b) = {
            let s = t.shape(x);
            (s.dims()[0], s.dims()[1])
        };
        let hd = self.cfg.hidden;
        let h0 = t.full(&[b, hd], 0.0);
        let hs = self.enc_gru.forward(t, p, x, h0, None);
        let hs = t.reshape(hs, &[lm * b, hd]);
        let last = push_ids(t, b, |r| ((lengths[r] - 1) * b + r) as u32);
        let h = t.gather_rows(hs, last);
        let y = self.enc_out.forward(t, p, h, Act::None);
        self.enc_norm.forward(t, p, y)
    }

    /// The captioning loss of eq. 5.5: teacher-forced decoding from `context: [B, C]` (the
    /// agent's communication context, the decoder's initial state) towards the oracle
    /// sentences `targets: [B, l]` (row-major, `ids…, EOS, 0…`), with inputs
    /// `[SOS, y_0, …, y_{l−2}]`; mean NLL of the log-softmax outputs over the non-padding
    /// targets (PyTorch's `NLLLoss(ignore_index=0)`). Padding columns common to all rows are
    /// trimmed first, as the authors do (the value is unchanged). An all-padding batch gives 0.
    pub fn caption_loss(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        targets: &[u32],
        l: usize,
    ) -> Var {
        let cs = t.shape(context);
        let (b, c) = (cs.rows(), cs.last());
        assert_eq!(c, self.context_dim, "caption_loss: context must be [B, C]");
        assert!(b > 0, "caption_loss: empty batch");
        assert_eq!(targets.len(), b * l, "caption_loss: targets must be [B, l]");
        let lm = (0..b)
            .map(|r| {
                let row = &targets[r * l..(r + 1) * l];
                row.iter().rposition(|&x| x != PAD).map_or(0, |k| k + 1)
            })
            .max()
            .unwrap_or(0)
            .max(1);
        let logits = self.teacher_forced(t, p, context, targets, l, lm);
        let logp = t.log_softmax(logits);
        let tg = push_ids(t, lm * b, |k| targets[(k % b) * l + k / b]);
        t.nll(logp, tg, Some(PAD))
    }

    /// The decoder's logits `[steps·B, V]` (time-major rows `s·B + r`) from `context: [B, C]`,
    /// teacher-forced on `sentences: [B, l]`: step 0 reads `<SOS>`, step `s` the sentence's
    /// token `s − 1`, in one GRU unroll.
    fn teacher_forced(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        sentences: &[u32],
        l: usize,
        steps: usize,
    ) -> Var {
        let cs = t.shape(context);
        let (b, c) = (cs.rows(), cs.last());
        let inputs = push_ids(t, steps * b, |k| {
            let (s, r) = (k / b, k % b);
            if s == 0 {
                SOS
            } else {
                sentences[r * l + s - 1]
            }
        });
        let x = self.embedding.forward(t, p, inputs);
        let x = t.reshape(x, &[steps, b, self.cfg.embed_dim]);
        let hs = self.dec_gru.forward(t, p, x, context, None);
        let hs = t.reshape(hs, &[steps * b, c]);
        self.dec_out.forward(t, p, hs, Act::None)
    }

    fn decoder_leaves(&self, t: &mut Tape, p: &Params) -> DecoderLeaves {
        DecoderLeaves {
            emb: t.param(p, self.embedding.weight),
            w_ih: t.param(p, self.dec_gru.weight_ih),
            w_hh: t.param(p, self.dec_gru.weight_hh),
            b_ih: t.param(p, self.dec_gru.bias_ih),
            b_hh: t.param(p, self.dec_gru.bias_hh),
            out_w: t.param(p, self.dec_out.weight),
            out_b: self.dec_out.bias.map(|b| t.param(p, b)),
        }
    }

    /// Greedy decoding (the authors' message generation): from each context row of
    /// `context: [B, C]` and `<SOS>`, feed back the argmax token for up to `max_len` steps,
    /// stopping as soon as every sentence has emitted EOS. Writes `out: [B, max_len]`
    /// row-major, 0 after each EOS (and everywhere past an early stop).
    ///
    /// `tape` is a scratch tape: it is reset and recorded without gradients. Reusing the same
    /// tape for the same batch size, nothing is allocated after the first call.
    pub fn generate(
        &self,
        p: &Params,
        tape: &mut Tape,
        context: &[f32],
        max_len: usize,
        out: &mut [u32],
    ) {
        self.greedy(p, tape, context, max_len, Decode::Free, out);
    }

    /// The decoder of [`LanguageModel::generate`] ([`Decode::Free`]),
    /// [`LanguageModel::generate_words`] ([`Decode::Words`]: `<SOS>`/`<EOS>` masked, `l − 1`
    /// words, then EOS) and [`LanguageModel::sample_words`] ([`Decode::SampledWords`]).
    fn greedy(
        &self,
        p: &Params,
        tape: &mut Tape,
        context: &[f32],
        l: usize,
        mut how: Decode,
        out: &mut [u32],
    ) {
        let words = !matches!(how, Decode::Free);
        let c = self.context_dim;
        assert!(
            context.len().is_multiple_of(c),
            "generate: context must be [B, C]"
        );
        let b = context.len() / c;
        assert_eq!(out.len(), b * l, "generate: out must be [B, max_len]");
        out.fill(PAD);
        if b == 0 || l == 0 {
            return;
        }
        let t = tape;
        t.reset();
        t.set_frozen(true);
        let d = self.decoder_leaves(t, p);
        let mask = words.then(|| self.word_mask(t, b));
        let mut h = t.input(context, &[b, c]);
        if let Decode::SampledWords(_, Some(lp)) = &mut how {
            lp.fill(0.0);
        }
        let sos = push_ids(t, b, |_| SOS);
        let mut x = t.embedding(d.emb, sos);
        // with words only, no sentence ends early (EOS cannot be chosen)
        let steps = if words { l - 1 } else { l };
        for s in 0..steps {
            h = t.gru_cell(x, h, d.w_ih, d.w_hh, d.b_ih, d.b_hh);
            let mut logits = t.linear(h, d.out_w, d.out_b, Act::None);
            if let Some(m) = mask {
                logits = t.add(logits, m);
            }
            let raw = logits;
            if let Decode::SampledWords(rng, _) = &mut how {
                // the Gumbel-max trick, drawn as `Tape::gumbel_softmax` draws its noise
                let g = F32_SCRATCH.with(|g| {
                    let mut g = g.borrow_mut();
                    g.clear();
                    g.extend((0..b * self.vocab).map(|_| gumbel_noise(rng) as f32));
                    t.input(&g, &[b, self.vocab])
                });
                logits = t.add(logits, g);
            }
            let ids = t.argmax(logits);
            if let Decode::SampledWords(_, Some(lp)) = &mut how {
                // log softmax of the drawn word, from the logits before the noise
                let (lv, v) = (t.value(raw), self.vocab);
                for (r, &id) in t.ids_slice(ids).iter().enumerate() {
                    let row = &lv[r * v..(r + 1) * v];
                    lp[r] = (lp[r] - log_sum_exp(row) as f32) + row[id as usize];
                }
            }
            let mut all_done = true;
            for (r, &id) in t.ids_slice(ids).iter().enumerate() {
                let row = &mut out[r * l..(r + 1) * l];
                if row[..s].contains(&EOS) {
                    continue;
                }
                row[s] = id;
                all_done &= id == EOS;
            }
            if all_done {
                break;
            }
            x = t.embedding(d.emb, ids);
        }
        if words {
            for r in 0..b {
                out[r * l + l - 1] = EOS;
            }
        }
        t.set_frozen(false);
    }

    /// The `[B, V]` additive logit mask of the emergent-discrete speakers: 0 on the words,
    /// −10⁴ on `<SOS>` (= padding) and `<EOS>`. Their sentences are always `l − 1` words and
    /// an EOS: a straight-through gradient linearises a token *substitution*, and for EOS or
    /// padding that is not what choosing them does (one ends the sentence, the other is
    /// dropped from the broadcast), so a speaker free to pick them drifts to empty messages.
    fn word_mask(&self, t: &mut Tape, b: usize) -> Var {
        self.constant_rows(t, b, |row| {
            row[SOS as usize] = -1e4;
            row[EOS as usize] = -1e4;
        })
    }

    /// `[B, V]` one-hot rows of `<EOS>`: the last token of every emergent-discrete sentence.
    fn eos_rows(&self, t: &mut Tape, b: usize) -> Var {
        self.constant_rows(t, b, |row| row[EOS as usize] = 1.0)
    }

    /// A constant `[B, V]` input, each row zeros then `set`, staged without allocating.
    fn constant_rows(&self, t: &mut Tape, b: usize, set: impl Fn(&mut [f32])) -> Var {
        let v = self.vocab;
        F32_SCRATCH.with(|m| {
            let mut m = m.borrow_mut();
            m.clear();
            m.resize(b * v, 0.0);
            m.chunks_mut(v).for_each(&set);
            t.input(&m, &[b, v])
        })
    }

    /// Greedy decoding of the emergent-discrete speakers: like [`LanguageModel::generate`]
    /// but over the words only, exactly `l − 1` of them, then EOS (see
    /// [`LanguageModel::generate_gumbel_with`]). Writes `out: [B, l]` row-major.
    pub fn generate_words(
        &self,
        p: &Params,
        tape: &mut Tape,
        context: &[f32],
        l: usize,
        out: &mut [u32],
    ) {
        self.greedy(p, tape, context, l, Decode::Words, out);
    }

    /// The emergent-discrete speakers' rollout sampling: [`LanguageModel::generate_words`]
    /// with each word the argmax of its logits plus fresh Gumbel noise, i.e. a draw from the
    /// word softmax. For the same draws these are the words the hard samples of
    /// [`LanguageModel::generate_gumbel_with`] choose (dividing by the temperature does not
    /// move an argmax), but nothing differentiable is built: acting needs only the ids, and
    /// an update rebuilds the gradient path from them ([`LanguageModel::straight_through`]).
    /// Writes `out: [B, l]` row-major, `l − 1` words then EOS, and with `logp: Some([B])`
    /// each sentence's log-probability `Σ_s log softmax(logits_s)[word_s]` (what
    /// [`LanguageModel::straight_through`] returns for the same words and parameters: the
    /// old log-probability of `mappo.message_pg`).
    #[allow(clippy::too_many_arguments)]
    pub fn sample_words(
        &self,
        p: &Params,
        tape: &mut Tape,
        context: &[f32],
        l: usize,
        rng: &mut Rng,
        logp: Option<&mut [f32]>,
        out: &mut [u32],
    ) {
        self.greedy(p, tape, context, l, Decode::SampledWords(rng, logp), out);
    }

    /// [`LanguageModel::generate_gumbel_with`] with hard (straight-through) samples, the
    /// emergent-discrete speakers' rollout sampling.
    pub fn generate_gumbel(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        l: usize,
        rng: &mut Rng,
    ) -> (Var, Vec<u32>) {
        self.generate_gumbel_with(t, p, context, l, true, rng)
    }

    /// Differentiable decoding for the emergent-discrete agents: from each context row of
    /// `context: [B, C]` and `<SOS>`, `l − 1` words, each a Gumbel-softmax sample of the word
    /// logits (`<SOS>`/`<EOS>` masked out, see [`LanguageModel::generate_words`]) with the
    /// learned temperature `τ = 1/(softplus(Linear(h)) + 0.5)` (seed-code §2.4), the next
    /// *input* being that sample embedded by `onehot · table`; then one constant EOS row.
    ///
    /// Returns the tokens `[l, B, V]` (time-major, ready for
    /// [`LanguageModel::encode_onehot`] with every length `l`; differentiable w.r.t. `context`
    /// and the decoder) and their argmax ids `[B, l]` row-major, EOS last. With `hard = true`
    /// the rows are one-hot with the soft sample's gradient (straight-through); `hard = false`
    /// returns the soft samples themselves (a smooth relaxation, which a finite-difference
    /// check can verify).
    ///
    /// (The authors' emergent-discrete agents emit free-length argmax ids and never train
    /// them; this is the differentiable channel the thesis describes, at the fixed length.)
    pub fn generate_gumbel_with(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        l: usize,
        hard: bool,
        rng: &mut Rng,
    ) -> (Var, Vec<u32>) {
        let cs = t.shape(context);
        let (b, c, v) = (cs.rows(), cs.last(), self.vocab);
        assert_eq!(
            c, self.context_dim,
            "generate_gumbel: context must be [B, C]"
        );
        assert!(b > 0 && l > 0, "generate_gumbel: empty batch or length");
        let d = self.decoder_leaves(t, p);
        let tau_w = t.param(p, self.dec_tau.weight);
        let tau_b = self.dec_tau.bias.map(|b| t.param(p, b));
        let mask = self.word_mask(t, b);
        let mut ids = vec![PAD; b * l];
        let mut steps = Vec::with_capacity(l);
        let sos = push_ids(t, b, |_| SOS);
        let mut x = t.embedding(d.emb, sos);
        let mut h = context;
        for s in 0..l - 1 {
            h = t.gru_cell(x, h, d.w_ih, d.w_hh, d.b_ih, d.b_hh);
            let logits = t.linear(h, d.out_w, d.out_b, Act::None);
            let logits = t.add(logits, mask);
            let tau = temperature(t, tau_w, tau_b, h);
            let tok = t.gumbel_softmax(logits, Some(tau), 0.0, hard, rng);
            let am = t.argmax(tok);
            for (r, &id) in t.ids_slice(am).iter().enumerate() {
                ids[r * l + s] = id;
            }
            steps.push(t.reshape(tok, &[1, b * v]));
            x = t.matmul(tok, d.emb, false, false);
        }
        for r in 0..b {
            ids[r * l + l - 1] = EOS;
        }
        let eos = self.eos_rows(t, b);
        steps.push(t.reshape(eos, &[1, b * v]));
        // [1, B·V] pieces concatenated along the last dim are the time-major [l, B, V]
        let all = t.concat(&steps);
        (t.reshape(all, &[l, b, v]), ids)
    }

    /// The emergent-discrete speaker in an update: teacher-forced on the words it sent in the
    /// rollout (`sent: [B, l]` ids, `l − 1` words then EOS, as
    /// [`LanguageModel::generate_gumbel_with`] makes them), each word row a straight-through
    /// Gumbel-softmax sample (Jang et al., 2017) whose value is the one-hot of the sent word and
    /// whose gradient is that of the soft sample `softmax((logits + g)/τ)` under the current
    /// parameters and learned temperature. The noise `g` is drawn from its distribution
    /// *given* that the sent word is the sample's argmax (the max is `Gumbel(logsumexp)`, the
    /// others truncated Gumbels below it), so the gradient is that of a draw that chose the
    /// word the listeners heard, which is all the rollout's own draw was known to satisfy.
    /// The next input is the row embedded by `onehot · table`. Returns `[l, B, V]` time-major
    /// rows, the last a constant EOS, differentiable w.r.t. `context: [B, C]`, the decoder and
    /// its temperature head; with `pg`, each sentence's log-probability under the word softmax
    /// and the sum of its words' entropies too (`[B]` each, for `mappo.message_pg`).
    #[allow(clippy::too_many_arguments)]
    pub fn straight_through(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        sent: &[u32],
        l: usize,
        rng: &mut Rng,
        pg: bool,
    ) -> Spoken {
        let b = t.shape(context).rows();
        let v = self.vocab;
        assert!(l > 0, "straight_through: empty sentences");
        assert_eq!(sent.len(), b * l, "straight_through: sent must be [B, l]");
        let d = self.decoder_leaves(t, p);
        let tau_w = t.param(p, self.dec_tau.weight);
        let tau_b = self.dec_tau.bias.map(|b| t.param(p, b));
        let mask = self.word_mask(t, b);
        let sos = push_ids(t, b, |_| SOS);
        let mut x = t.embedding(d.emb, sos);
        let mut h = context;
        let mut steps = Vec::with_capacity(l);
        let mut hard = vec![0.0f32; b * v];
        let mut noise = vec![0.0f32; b * v];
        let spoken = pg.then(|| self.sentence_logp(t, p, context, sent, l));
        for s in 0..l - 1 {
            h = t.gru_cell(x, h, d.w_ih, d.w_hh, d.b_ih, d.b_hh);
            let logits = t.linear(h, d.out_w, d.out_b, Act::None);
            let logits = t.add(logits, mask);
            let tau = temperature(t, tau_w, tau_b, h);
            hard.fill(0.0);
            let lv = t.value(logits);
            for r in 0..b {
                let k = sent[r * l + s] as usize;
                hard[r * v + k] = 1.0;
                posterior_gumbel(
                    &lv[r * v..(r + 1) * v],
                    k,
                    rng,
                    &mut noise[r * v..(r + 1) * v],
                );
            }
            let soft = t.gumbel_softmax_with_noise(logits, Some(tau), 0.0, false, &noise);
            let hv = t.input(&hard, &[b, v]);
            let ds = t.detach(soft);
            let diff = t.sub(soft, ds);
            let tok = t.add(diff, hv);
            steps.push(t.reshape(tok, &[1, b * v]));
            x = t.matmul(tok, d.emb, false, false);
        }
        let eos = self.eos_rows(t, b);
        steps.push(t.reshape(eos, &[1, b * v]));
        let all = t.concat(&steps);
        Spoken {
            tokens: t.reshape(all, &[l, b, v]),
            logp: spoken.map(|s| s.0),
            entropy: spoken.map(|s| s.1),
        }
    }

    /// The log-probabilities `[B]` of the sent sentences `sent: [B, l]` (`l − 1` words, then
    /// EOS) under the word softmax and the sums of their words' entropies `[B]`,
    /// [`LanguageModel::teacher_forced`] on the sent words. Not from
    /// [`LanguageModel::straight_through`]'s own steps (the same values): there each next input
    /// is a straight-through row, whose gradient would carry the previous word's soft-sample
    /// derivative into these terms, which do not depend on it.
    fn sentence_logp(
        &self,
        t: &mut Tape,
        p: &Params,
        context: Var,
        sent: &[u32],
        l: usize,
    ) -> (Var, Var) {
        let b = t.shape(context).rows();
        let words = l - 1;
        if words == 0 {
            // a one-slot sentence is EOS alone: probability 1, no entropy
            let zeros = vec![0.0f32; b];
            return (t.input(&zeros, &[b]), t.input(&zeros, &[b]));
        }
        let logits = self.teacher_forced(t, p, context, sent, l, words);
        let mask = self.word_mask(t, words * b);
        let logits = t.add(logits, mask);
        let lsm = t.log_softmax(logits);
        let ids = push_ids(t, words * b, |k| sent[(k % b) * l + k / b]);
        let lp = t.gather(lsm, ids);
        let en = t.entropy(logits);
        // time-major rows s·B + r to one row of `words` per sentence, summed
        let by_sentence = push_ids(t, words * b, |k| ((k % words) * b + k / words) as u32);
        let per_sentence = |t: &mut Tape, x: Var| {
            let x = t.reshape(x, &[words * b, 1]);
            let x = t.gather_rows(x, by_sentence);
            let x = t.reshape(x, &[b, words]);
            t.sum_last(x)
        };
        (per_sentence(t, lp), per_sentence(t, en))
    }

    /// The broadcasts of differentiable token rows: `tokens[i]` is agent `i`'s `[l, B, V]`
    /// (from [`LanguageModel::straight_through`]) and `ids` the sent ids `[B, N, l]`; each
    /// broadcast is every agent's rows up to its EOS, in agent order, then one constant EOS row,
    /// zero-padded. Returns `([width, B, V]` time-major, `lengths)`, ready for
    /// [`LanguageModel::encode_onehot`].
    pub fn broadcast_rows(
        &self,
        t: &mut Tape,
        tokens: &[Var],
        ids: &[u32],
        l: usize,
    ) -> (Var, Vec<usize>) {
        let n = tokens.len();
        let v = self.vocab;
        let b = ids.len() / (n * l);
        // all agents' rows in one table: row (s·B + r)·N + i
        let flat: Vec<Var> = tokens.iter().map(|&x| t.reshape(x, &[l * b, v])).collect();
        let table = t.concat(&flat);
        let table = t.reshape(table, &[l * b * n, v]);
        let mut srcs: Vec<Vec<usize>> = Vec::with_capacity(b);
        for r in 0..b {
            let mut row = Vec::new();
            for i in 0..n {
                let m = &ids[(r * n + i) * l..(r * n + i + 1) * l];
                for (s, &id) in m.iter().enumerate() {
                    if id == EOS {
                        break;
                    }
                    if id != PAD {
                        row.push((s * b + r) * n + i);
                    }
                }
            }
            srcs.push(row);
        }
        let lengths: Vec<usize> = srcs.iter().map(|s| s.len() + 1).collect();
        let width = lengths.iter().copied().max().unwrap_or(1);
        let mut gather = vec![0u32; width * b];
        let mut mask = vec![0.0f32; width * b * v];
        let mut eos = vec![0.0f32; width * b * v];
        for (r, src) in srcs.iter().enumerate() {
            for (pos, &k) in src.iter().enumerate() {
                gather[pos * b + r] = k as u32;
                mask[(pos * b + r) * v..(pos * b + r + 1) * v].fill(1.0);
            }
            eos[(src.len() * b + r) * v + EOS as usize] = 1.0;
        }
        let gid = t.ids(&gather);
        let g = t.gather_rows(table, gid);
        let m = t.input(&mask, &[width * b, v]);
        let e = t.input(&eos, &[width * b, v]);
        let g = t.mul(g, m);
        let y = t.add(g, e);
        (t.reshape(y, &[width, b, v]), lengths)
    }

    /// The symmetric CLIP loss of eq. 5.1–5.4 as the authors compute it: the cosine
    /// similarities between `V(joint_enc)` (the [`LanguageModel::clip_obs`] LN-MLP on the
    /// critic's joint-observation encoding `[B, H]`) and the encoded broadcasts
    /// `broadcast_enc: [B, C]`, times [`LanguageConfig::temperature`], then
    /// `(CE(S, diag) + CE(Sᵀ, diag))/2`. Rows with identical broadcasts still count as
    /// negatives of each other, as in the authors' code.
    pub fn clip_loss(&self, t: &mut Tape, p: &Params, joint_enc: Var, broadcast_enc: Var) -> Var {
        let v = self.clip_obs.forward(t, p, joint_enc);
        t.clip_loss(v, broadcast_enc, self.cfg.temperature)
    }
}

/// The learned Gumbel temperature of each row of the decoder state `h` (seed-code §2.4):
/// `τ = 1/(softplus(Linear(h)) + 0.5)`, computed as `exp(−ln(softplus(·) + 0.5))`.
fn temperature(t: &mut Tape, w: Var, b: Option<Var>, h: Var) -> Var {
    let tl = t.linear(h, w, b, Act::None);
    let sp = t.softplus(tl);
    let den = t.affine(sp, 1.0, 0.5);
    let lden = t.log(den);
    let nl = t.scale(lden, -1.0);
    t.exp(nl)
}

/// `ln Σ exp(x)` of a row, from its maximum (in f64).
fn log_sum_exp(x: &[f32]) -> f64 {
    let mx = x.iter().fold(f64::NEG_INFINITY, |a, &v| a.max(v as f64));
    mx + x.iter().map(|&v| (v as f64 - mx).exp()).sum::<f64>().ln()
}

/// Gumbel noise `g` for one row of `logits` conditioned on `argmax(logits + g) = k`: the
/// maximum `logits[k] + g[k]` is `Gumbel(logsumexp(logits))`, every other perturbed logit a
/// `Gumbel(logits[i])` truncated below it, `−ln(e^{−M} + E·e^{−logits[i]})` with `E ~ Exp(1)`
/// (computed in log space, so masked logits of −10⁴ stay finite).
pub fn posterior_gumbel(logits: &[f32], k: usize, rng: &mut Rng, g: &mut [f32]) {
    let top = log_sum_exp(logits) + gumbel_noise(rng);
    for (i, (&th, gi)) in logits.iter().zip(g.iter_mut()).enumerate() {
        let th = th as f64;
        let x = if i == k {
            top
        } else {
            // −ln(e^{−top} + e^{ln E − θ})
            let e = -(rng.f64().max(1e-300).ln());
            let (a, b) = (-top, e.ln() - th);
            let m = a.max(b);
            -(m + ((a - m).exp() + (b - m).exp()).ln())
        };
        *gi = (x - th) as f32;
    }
}

/// Checks the arguments of the id encoders (a non-empty `[B, l]` batch, every length in
/// `1..=l`) and returns the longest length.
fn check_id_batch(tokens: &[u32], lengths: &[usize], l: usize) -> usize {
    let b = lengths.len();
    assert!(b > 0, "encode_ids: empty batch");
    assert_eq!(tokens.len(), b * l, "encode_ids: tokens must be [B, l]");
    check_lengths(lengths, l, "encode_ids")
}

/// Checks `1 ≤ lengths[b] ≤ l` and returns the longest.
fn check_lengths(lengths: &[usize], l: usize, what: &str) -> usize {
    let mut lm = 0;
    for (b, &n) in lengths.iter().enumerate() {
        assert!(
            (1..=l).contains(&n),
            "{what}: sentence {b} has length {n}, not in 1..={l}"
        );
        lm = lm.max(n);
    }
    lm
}

/// Length of each sentence of `ids: [B, l]` counting its first EOS (`l` if there is none):
/// the `lengths` that [`LanguageModel::encode_ids`] / [`LanguageModel::encode_onehot`] take
/// for generated messages. Clears `out` first.
pub fn sentence_lengths(ids: &[u32], l: usize, out: &mut Vec<usize>) {
    out.clear();
    if l == 0 {
        return;
    }
    out.extend(
        ids.chunks(l)
            .map(|row| row.iter().position(|&x| x == EOS).map_or(l, |k| k + 1)),
    );
}

/// Appends the broadcast of one step to `out` and returns its length (seed-code §2.4
/// "Broadcast"): the words of every agent's message `messages: [N, l]` (row-major, each
/// `ids…, EOS, 0…`) up to its first EOS, padding dropped, concatenated in agent order, then a
/// single EOS. Agents with an empty message contribute nothing; the result is at least `[EOS]`.
pub fn broadcast(messages: &[u32], l: usize, out: &mut Vec<u32>) -> usize {
    let start = out.len();
    if l > 0 {
        for msg in messages.chunks(l) {
            out.extend(
                msg.iter()
                    .take_while(|&&x| x != EOS)
                    .filter(|&&x| x != PAD)
                    .copied(),
            );
        }
    }
    out.push(EOS);
    out.len() - start
}

/// The broadcasts of a batch, padded for [`LanguageModel::encode_ids`]: `messages` holds
/// `B` items of `n_agents` messages of `l` ids each (`[B, N, l]` row-major); `tokens` becomes
/// `[B, width]` (0-padded) and `lengths` the length of each broadcast. Returns `width`, the
/// longest broadcast. Both vectors are cleared first and keep their capacity.
pub fn broadcast_batch(
    messages: &[u32],
    n_agents: usize,
    l: usize,
    tokens: &mut Vec<u32>,
    lengths: &mut Vec<usize>,
) -> usize {
    tokens.clear();
    lengths.clear();
    let per = n_agents * l;
    if per == 0 {
        return 0;
    }
    assert!(
        messages.len().is_multiple_of(per),
        "broadcast_batch: messages must be [B, N, l]"
    );
    // first pass: lengths (the concatenation never exceeds N·(l − 1) + 1 tokens)
    for item in messages.chunks(per) {
        let n: usize = item
            .chunks(l)
            .map(|m| {
                m.iter()
                    .take_while(|&&x| x != EOS)
                    .filter(|&&x| x != PAD)
                    .count()
            })
            .sum();
        lengths.push(n + 1);
    }
    let width = lengths.iter().copied().max().unwrap_or(0);
    for item in messages.chunks(per) {
        let start = tokens.len();
        broadcast(item, l, tokens);
        tokens.resize(start + width, PAD);
    }
    width
}

/// Whether two id sequences are identical (the authors' `ratio_gen_perf` compares the full
/// padded generated and oracle sequences).
pub fn exact_match(a: &[u32], b: &[u32]) -> bool {
    a == b
}

/// Per-token agreement of a generated sentence with its oracle: `(correct, counted)` over the
/// oracle's non-padding positions (EOS included); a generated sentence shorter than the oracle
/// counts the missing positions as wrong.
pub fn token_matches(generated: &[u32], oracle: &[u32]) -> (usize, usize) {
    let mut correct = 0;
    let mut counted = 0;
    for (k, &o) in oracle.iter().enumerate() {
        if o == PAD {
            continue;
        }
        counted += 1;
        correct += usize::from(generated.get(k) == Some(&o));
    }
    (correct, counted)
}

/// Running message-accuracy metrics over batches of padded sentences: the exact-match ratio
/// (`ratio_gen_perf`, seed-code §2.4 "Metrics") and the per-token accuracy.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct MessageAccuracy {
    /// Sentences compared.
    pub messages: usize,
    /// Sentences whose padded ids equal the oracle's exactly.
    pub exact: usize,
    /// Non-padding oracle tokens compared.
    pub tokens: usize,
    /// Of those, tokens the generated sentence has at the same position.
    pub correct: usize,
}

impl MessageAccuracy {
    /// Adds a batch `generated`, `oracle`: `[B, l]` row-major each.
    pub fn add(&mut self, generated: &[u32], oracle: &[u32], l: usize) {
        assert_eq!(
            generated.len(),
            oracle.len(),
            "MessageAccuracy: batch sizes"
        );
        if l == 0 {
            return;
        }
        for (g, o) in generated.chunks(l).zip(oracle.chunks(l)) {
            self.messages += 1;
            self.exact += usize::from(exact_match(g, o));
            let (c, n) = token_matches(g, o);
            self.correct += c;
            self.tokens += n;
        }
    }

    /// Fraction of exactly matching sentences (0 when none were compared).
    pub fn exact_ratio(&self) -> f64 {
        ratio(self.exact, self.messages)
    }

    /// Fraction of correct non-padding oracle tokens (0 when none were compared).
    pub fn token_accuracy(&self) -> f64 {
        ratio(self.correct, self.tokens)
    }
}

fn ratio(a: usize, b: usize) -> f64 {
    if b == 0 {
        0.0
    } else {
        a as f64 / b as f64
    }
}
