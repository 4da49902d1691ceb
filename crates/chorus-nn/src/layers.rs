//! Layers of the thesis' agents as parameter handles: each constructor registers PyTorch-named
//! tensors in a [`Params`] store and initialises them the way the authors' code does; each
//! `forward` records the layer on a [`Tape`]. The same handles drive the allocation-free
//! inference path in [`crate::infer`].

use chorus_rng::Rng;

use crate::init;
use crate::math::Act;
use crate::params::{ParamId, Params};
use crate::tape::{Ids, Tape, Var};

/// `y = act(x · Wᵀ + b)`, weight `[out, in]` (PyTorch layout and names `weight`, `bias`).
#[derive(Clone, Copy, Debug)]
pub struct Linear {
    /// `[out, in]`.
    pub weight: ParamId,
    /// `[out]`, if the layer has a bias.
    pub bias: Option<ParamId>,
    /// Input features.
    pub inp: usize,
    /// Output features.
    pub out: usize,
}

/// How a new layer's weights are drawn.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WeightInit {
    /// Orthogonal with this gain, bias 0 (the seed code's choice almost everywhere).
    Orthogonal(f32),
    /// PyTorch's default `nn.Linear` / `nn.GRU` init.
    Torch,
}

impl Linear {
    /// Registers `{name}.weight` and `{name}.bias` and initialises them.
    pub fn new(
        p: &mut Params,
        name: &str,
        inp: usize,
        out: usize,
        bias: bool,
        wi: WeightInit,
        rng: &mut Rng,
    ) -> Linear {
        let weight = p.add(&format!("{name}.weight"), &[out, inp]);
        let bias = bias.then(|| p.add(&format!("{name}.bias"), &[out]));
        let l = Linear {
            weight,
            bias,
            inp,
            out,
        };
        l.init(p, wi, rng);
        l
    }

    /// Re-draws the parameters.
    pub fn init(&self, p: &mut Params, wi: WeightInit, rng: &mut Rng) {
        match wi {
            WeightInit::Orthogonal(g) => {
                init::orthogonal(p.get_mut(self.weight), self.out, self.inp, g, rng);
                if let Some(b) = self.bias {
                    p.get_mut(b).fill(0.0);
                }
            }
            WeightInit::Torch => {
                init::torch_linear(p.get_mut(self.weight), None, self.inp, rng);
                if let Some(b) = self.bias {
                    init::torch_linear(&mut [], Some(p.get_mut(b)), self.inp, rng);
                }
            }
        }
    }

    /// Records the layer on the tape.
    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var, act: Act) -> Var {
        let w = t.param(p, self.weight);
        let b = self.bias.map(|b| t.param(p, b));
        t.linear(x, w, b, act)
    }
}

/// A stack of linear layers with one hidden activation and an optional output activation.
#[derive(Clone, Debug)]
pub struct Mlp {
    /// The layers, input first.
    pub layers: Vec<Linear>,
    /// Activation after every hidden layer.
    pub act: Act,
    /// Activation after the last layer.
    pub out_act: Act,
}

impl Mlp {
    /// `sizes = [in, h1, ..., out]`; layers named `{name}.{k}`.
    pub fn new(
        p: &mut Params,
        name: &str,
        sizes: &[usize],
        act: Act,
        out_act: Act,
        wi: WeightInit,
        rng: &mut Rng,
    ) -> Mlp {
        let layers = sizes
            .windows(2)
            .enumerate()
            .map(|(k, w)| Linear::new(p, &format!("{name}.{k}"), w[0], w[1], true, wi, rng))
            .collect();
        Mlp {
            layers,
            act,
            out_act,
        }
    }

    /// Records the MLP on the tape.
    pub fn forward(&self, t: &mut Tape, p: &Params, mut x: Var) -> Var {
        let n = self.layers.len();
        for (k, l) in self.layers.iter().enumerate() {
            x = l.forward(t, p, x, if k + 1 == n { self.out_act } else { self.act });
        }
        x
    }
}

/// One-layer GRU with PyTorch's parameter names and gate layout (`r, z, n`).
#[derive(Clone, Copy, Debug)]
pub struct Gru {
    /// `[3H, I]`.
    pub weight_ih: ParamId,
    /// `[3H, H]`.
    pub weight_hh: ParamId,
    /// `[3H]`.
    pub bias_ih: ParamId,
    /// `[3H]`.
    pub bias_hh: ParamId,
    /// Input size I.
    pub inp: usize,
    /// Hidden size H.
    pub hidden: usize,
}

impl Gru {
    /// Registers `{name}.weight_ih` etc. (`Torch` = `U(±1/√H)` everywhere; `Orthogonal(g)` =
    /// orthogonal weights, zero biases, as the MAPPO code does).
    pub fn new(
        p: &mut Params,
        name: &str,
        inp: usize,
        hidden: usize,
        wi: WeightInit,
        rng: &mut Rng,
    ) -> Gru {
        let g = Gru {
            weight_ih: p.add(&format!("{name}.weight_ih"), &[3 * hidden, inp]),
            weight_hh: p.add(&format!("{name}.weight_hh"), &[3 * hidden, hidden]),
            bias_ih: p.add(&format!("{name}.bias_ih"), &[3 * hidden]),
            bias_hh: p.add(&format!("{name}.bias_hh"), &[3 * hidden]),
            inp,
            hidden,
        };
        match wi {
            WeightInit::Torch => {
                for id in [g.weight_ih, g.weight_hh, g.bias_ih, g.bias_hh] {
                    init::torch_rnn(p.get_mut(id), hidden, rng);
                }
            }
            WeightInit::Orthogonal(gain) => {
                init::orthogonal(p.get_mut(g.weight_ih), 3 * hidden, inp, gain, rng);
                init::orthogonal(p.get_mut(g.weight_hh), 3 * hidden, hidden, gain, rng);
                p.get_mut(g.bias_ih).fill(0.0);
                p.get_mut(g.bias_hh).fill(0.0);
            }
        }
        g
    }

    fn leaves(&self, t: &mut Tape, p: &Params) -> [Var; 4] {
        [self.weight_ih, self.weight_hh, self.bias_ih, self.bias_hh].map(|id| t.param(p, id))
    }

    /// Unrolls `x: [T, B, I]` from `h0: [B, H]` -> `[T, B, H]` (see [`Tape::gru`] for `reset`).
    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var, h0: Var, reset: Option<Var>) -> Var {
        let [a, b, c, d] = self.leaves(t, p);
        t.gru(x, h0, a, b, c, d, reset)
    }

    /// One step `x: [B, I]`, `h: [B, H]` -> `[B, H]`.
    pub fn cell(&self, t: &mut Tape, p: &Params, x: Var, h: Var) -> Var {
        let [a, b, c, d] = self.leaves(t, p);
        t.gru_cell(x, h, a, b, c, d)
    }
}

/// Layer norm over the last dim (`weight` = 1, `bias` = 0 at init, eps 1e-5 like PyTorch).
#[derive(Clone, Copy, Debug)]
pub struct LayerNorm {
    /// `[D]`.
    pub weight: ParamId,
    /// `[D]`.
    pub bias: ParamId,
    /// Variance epsilon.
    pub eps: f32,
}

impl LayerNorm {
    /// Registers `{name}.weight`, `{name}.bias`.
    pub fn new(p: &mut Params, name: &str, dim: usize) -> LayerNorm {
        let weight = p.add(&format!("{name}.weight"), &[dim]);
        let bias = p.add(&format!("{name}.bias"), &[dim]);
        p.get_mut(weight).fill(1.0);
        LayerNorm {
            weight,
            bias,
            eps: 1e-5,
        }
    }

    /// Records the layer on the tape.
    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let w = t.param(p, self.weight);
        let b = t.param(p, self.bias);
        t.layer_norm(x, w, b, self.eps)
    }
}

/// Token embedding table `[V, E]` (`N(0, 1)` init, PyTorch's default).
#[derive(Clone, Copy, Debug)]
pub struct Embedding {
    /// `[V, E]`.
    pub weight: ParamId,
    /// Vocabulary size.
    pub vocab: usize,
    /// Embedding size.
    pub dim: usize,
}

impl Embedding {
    /// Registers `{name}.weight`.
    pub fn new(p: &mut Params, name: &str, vocab: usize, dim: usize, rng: &mut Rng) -> Embedding {
        let weight = p.add(&format!("{name}.weight"), &[vocab, dim]);
        init::normal(p.get_mut(weight), 0.0, 1.0, rng);
        Embedding { weight, vocab, dim }
    }

    /// Looks up `ids` -> `[N, E]`.
    pub fn forward(&self, t: &mut Tape, p: &Params, ids: Ids) -> Var {
        let w = t.param(p, self.weight);
        t.embedding(w, ids)
    }

    /// Embeds one-hot (or soft) rows `x: [N, V]` by `x · table`, so gradients flow into `x`
    /// (the Gumbel-softmax decoder feeds its own samples back this way).
    pub fn forward_onehot(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let w = t.param(p, self.weight);
        t.matmul(x, w, false, false)
    }
}

/// The QMIX mixing network (JIM code, `QMixer`): hypernetworks on the state give
/// `W1 = |Linear(s → N·E)|`, `b1 = Linear(s → E)`, `w2 = |Linear(s → E)|` and
/// `b2 = Linear(ReLU(Linear(s → 64)) → 1)`; `Q_tot = ELU(q · W1 + b1) · w2 + b2`.
///
/// The three single-layer hypernetworks are stored weights-first then biases-first, each
/// tensor keeping its PyTorch name, so one [`Tape::param_rows`] leaf turns them into a single
/// GEMM whose output the fused [`Tape::qmix_mix`] reads in place.
#[derive(Clone, Copy, Debug)]
pub struct QMixer {
    /// First of the three consecutive hypernetwork weights (`hyper_w1.weight`).
    pub w_first: ParamId,
    /// Last of them (`hyper_w2.weight`).
    pub w_last: ParamId,
    /// First of the three consecutive biases.
    pub b_first: ParamId,
    /// Last of them.
    pub b_last: ParamId,
    /// `hyper_b2.0`: state → 64, ReLU.
    pub b2_hidden: Linear,
    /// `hyper_b2.2`: 64 → 1.
    pub b2_out: Linear,
    /// Number of agents N.
    pub agents: usize,
    /// Mixing embedding size E (32 in the thesis).
    pub embed: usize,
    /// State size.
    pub state: usize,
}

impl QMixer {
    /// Registers the mixer under `{name}.hyper_*` (PyTorch default init for the hypernetworks,
    /// orthogonal gain √2 with zero bias for the `b2` MLP, as the JIM code does).
    pub fn new(
        p: &mut Params,
        name: &str,
        agents: usize,
        state: usize,
        embed: usize,
        rng: &mut Rng,
    ) -> QMixer {
        let outs = [agents * embed, embed, embed];
        let names = ["hyper_w1", "hyper_b1", "hyper_w2"];
        let ws: Vec<ParamId> = names
            .iter()
            .zip(outs)
            .map(|(n, o)| p.add(&format!("{name}.{n}.weight"), &[o, state]))
            .collect();
        let bs: Vec<ParamId> = names
            .iter()
            .zip(outs)
            .map(|(n, o)| p.add(&format!("{name}.{n}.bias"), &[o]))
            .collect();
        for k in 0..3 {
            init::torch_linear(p.get_mut(ws[k]), None, state, rng);
            init::torch_linear(&mut [], Some(p.get_mut(bs[k])), state, rng);
        }
        let g = WeightInit::Orthogonal(2f32.sqrt());
        let b2_hidden = Linear::new(p, &format!("{name}.hyper_b2.0"), state, 64, true, g, rng);
        let b2_out = Linear::new(p, &format!("{name}.hyper_b2.2"), 64, 1, true, g, rng);
        QMixer {
            w_first: ws[0],
            w_last: ws[2],
            b_first: bs[0],
            b_last: bs[2],
            b2_hidden,
            b2_out,
            agents,
            embed,
            state,
        }
    }

    /// `q: [R, N]` agent values and `s: [R, state]` states -> `Q_tot: [R, 1]`.
    pub fn forward(&self, t: &mut Tape, p: &Params, q: Var, s: Var) -> Var {
        let (n, e) = (self.agents, self.embed);
        let trainable = t.param_trainable();
        let w = t.param_rows(p, self.w_first, self.w_last, trainable);
        let b = t.param_rows(p, self.b_first, self.b_last, trainable);
        let b = t.reshape(b, &[n * e + 2 * e]);
        let hyp = t.linear(s, w, Some(b), Act::None);
        let hid = self.b2_hidden.forward(t, p, s, Act::Relu);
        let b2 = self.b2_out.forward(t, p, hid, Act::None);
        t.qmix_mix(q, hyp, b2, n, e)
    }
}

/// The MAPPO code's MLP block (`MLPNetwork`, seed-code §2.4): `LN(in) → Linear(in, h) → ReLU →
/// LN(h) → [Linear(h, h) → ReLU → LN(h)] × n_hidden → Linear(h, out) → LN(out) → out_act`,
/// orthogonal weights with gain √2 and zero biases. The layer norm on the *output* is the
/// authors' and is kept.
#[derive(Clone, Debug)]
pub struct LnMlp {
    /// Layer norm of the input.
    pub in_norm: LayerNorm,
    /// Hidden layers, each followed by ReLU and a layer norm.
    pub hidden: Vec<(Linear, LayerNorm)>,
    /// The output layer.
    pub out: Linear,
    /// Layer norm of the output.
    pub out_norm: LayerNorm,
    /// Activation after the output norm.
    pub out_act: Act,
}

impl LnMlp {
    /// `inp → hidden` then `n_hidden` more `hidden → hidden` layers, then `hidden → out`;
    /// tensors named `{name}.*`.
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        p: &mut Params,
        name: &str,
        inp: usize,
        hidden: usize,
        out: usize,
        n_hidden: usize,
        out_act: Act,
        rng: &mut Rng,
    ) -> LnMlp {
        let g = WeightInit::Orthogonal(2f32.sqrt());
        let in_norm = LayerNorm::new(p, &format!("{name}.in_norm"), inp);
        let hidden_layers = (0..=n_hidden)
            .map(|k| {
                let i = if k == 0 { inp } else { hidden };
                (
                    Linear::new(p, &format!("{name}.fc{k}"), i, hidden, true, g, rng),
                    LayerNorm::new(p, &format!("{name}.norm{k}"), hidden),
                )
            })
            .collect();
        let out_l = Linear::new(p, &format!("{name}.out"), hidden, out, true, g, rng);
        let out_norm = LayerNorm::new(p, &format!("{name}.out_norm"), out);
        LnMlp {
            in_norm,
            hidden: hidden_layers,
            out: out_l,
            out_norm,
            out_act,
        }
    }

    /// Output size.
    pub fn out_dim(&self) -> usize {
        self.out.out
    }

    /// Records the block on the tape (`x: [.., inp]`).
    pub fn forward(&self, t: &mut Tape, p: &Params, x: Var) -> Var {
        let mut x = self.in_norm.forward(t, p, x);
        for (l, n) in &self.hidden {
            x = l.forward(t, p, x, Act::Relu);
            x = n.forward(t, p, x);
        }
        x = self.out.forward(t, p, x, Act::None);
        x = self.out_norm.forward(t, p, x);
        match self.out_act {
            Act::None => x,
            Act::Relu => t.relu(x),
            Act::Tanh => t.tanh(x),
            Act::Sigmoid => t.sigmoid(x),
            Act::Elu => t.elu(x),
        }
    }
}

/// The MAPPO code's recurrent layer (`RNNLayer`): a one-layer GRU (orthogonal weights, zero
/// biases) whose *outputs* pass a layer norm; the carried hidden state is the GRU's own.
#[derive(Clone, Copy, Debug)]
pub struct LnGru {
    /// The GRU.
    pub gru: Gru,
    /// Layer norm of its outputs.
    pub norm: LayerNorm,
}

impl LnGru {
    /// Registers `{name}.gru.*` and `{name}.norm.*` (GRU gain 1, as the MAPPO code).
    pub fn new(p: &mut Params, name: &str, inp: usize, hidden: usize, rng: &mut Rng) -> LnGru {
        LnGru {
            gru: Gru::new(
                p,
                &format!("{name}.gru"),
                inp,
                hidden,
                WeightInit::Orthogonal(1.0),
                rng,
            ),
            norm: LayerNorm::new(p, &format!("{name}.norm"), hidden),
        }
    }

    /// Unrolls `x: [T, B, I]` from `h0: [B, H]` with `reset: [T, B]` (0 = the hidden state is
    /// zeroed before that step) -> `(hidden states [T, B, H], normalised outputs [T, B, H])`.
    pub fn forward(
        &self,
        t: &mut Tape,
        p: &Params,
        x: Var,
        h0: Var,
        reset: Option<Var>,
    ) -> (Var, Var) {
        let h = self.gru.forward(t, p, x, h0, reset);
        let y = self.norm.forward(t, p, h);
        (h, y)
    }
}
