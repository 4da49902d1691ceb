//! Random network distillation (thesis eq. 4.1; Burda et al., 2019): the novelty of `s` is
//! `‖φ(s) − φ'(s)‖₂`, a frozen random target `φ` against a trained predictor `φ'`.

use chorus_nn::layers::Mlp;
use chorus_nn::optim::{Adam, AdamConfig};
use chorus_nn::{Params, Tape};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use super::mlp::{authors_mlp, forward_into, masked_mse_step, MlpScratch};
use crate::error::LearnError;

/// A target/predictor pair.
pub struct Rnd {
    target: Mlp,
    predictor: Mlp,
    /// Frozen target parameters.
    pub target_params: Params,
    /// Trained predictor parameters.
    pub params: Params,
    opt: Adam,
    tape: Tape,
    s1: MlpScratch,
    s2: MlpScratch,
    mask: Vec<f32>,
}

/// Serialisable state of an [`Rnd`].
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RndState {
    target: Vec<f32>,
    params: Vec<f32>,
    opt: Adam,
}

impl Rnd {
    /// Both networks `MLP(inp → hidden ×(hidden_layers+1) → embed)` (the authors' RND uses 3
    /// hidden layers, i.e. 5 linears), Adam with `lr`.
    pub fn new(
        inp: usize,
        embed: usize,
        hidden: usize,
        hidden_layers: usize,
        lr: f64,
        rng: &mut Rng,
    ) -> Result<Rnd, LearnError> {
        let mut target_params = Params::new();
        let target = authors_mlp(
            &mut target_params,
            "rnd.target",
            inp,
            hidden,
            hidden_layers,
            embed,
            rng,
        );
        let mut params = Params::new();
        let predictor = authors_mlp(
            &mut params,
            "rnd.predictor",
            inp,
            hidden,
            hidden_layers,
            embed,
            rng,
        );
        let opt = Adam::new(
            params.len(),
            AdamConfig {
                lr,
                ..AdamConfig::default()
            },
        )?;
        Ok(Rnd {
            target,
            predictor,
            target_params,
            params,
            opt,
            tape: Tape::new(),
            s1: MlpScratch::default(),
            s2: MlpScratch::default(),
            mask: Vec::new(),
        })
    }

    /// `RND(s) = ‖φ(s) − φ'(s)‖₂` (eq. 4.1) of one input row.
    pub fn novelty(&mut self, x: &[f32]) -> f32 {
        let mut out = [0.0];
        self.novelty_rows(x, 1, &mut out);
        out[0]
    }

    /// [`Rnd::novelty`] of each of the `rows` rows of `x: [rows, inp]` into `out[..rows]`,
    /// through one batched forward of each network.
    pub fn novelty_rows(&mut self, x: &[f32], rows: usize, out: &mut [f32]) {
        let inp = self.predictor.layers[0].inp;
        let e = self.predictor.layers.last().map_or(0, |l| l.out);
        let x = &x[..rows * inp];
        let t = forward_into(&self.target_params, &self.target, x, rows, &mut self.s1);
        let p = forward_into(&self.params, &self.predictor, x, rows, &mut self.s2);
        for (r, o) in out[..rows].iter_mut().enumerate() {
            let (tr, pr) = (&t[r * e..(r + 1) * e], &p[r * e..(r + 1) * e]);
            *o = tr
                .iter()
                .zip(pr)
                .map(|(a, b)| (a - b) * (a - b))
                .sum::<f32>()
                .sqrt();
        }
    }

    /// One Adam step on the mean squared distillation error over the rows of `x: [R, inp]`
    /// whose `mask` is 1 (the authors averaged over padded zero rows too). Returns the loss.
    pub fn train(&mut self, x: &[f32], mask: &[f32]) -> Result<f32, LearnError> {
        let r = mask.len();
        let inp = self.predictor.layers[0].inp;
        let e = self.predictor.layers.last().map_or(0, |l| l.out);
        self.mask.clear();
        for &m in mask {
            self.mask.extend(std::iter::repeat_n(m, e));
        }
        let tp = &mut self.tape;
        tp.reset();
        let xv = tp.input(&x[..r * inp], &[r, inp]);
        tp.set_frozen(true);
        let tv = self.target.forward(tp, &self.target_params, xv);
        tp.set_frozen(false);
        let pv = self.predictor.forward(tp, &self.params, xv);
        let mv = tp.input(&self.mask, &[r, e]);
        masked_mse_step(tp, pv, tv, mv, &mut self.params, &mut self.opt, "RND loss")
    }

    /// The state, for a checkpoint.
    pub fn state(&self) -> RndState {
        RndState {
            target: self.target_params.data.clone(),
            params: self.params.data.clone(),
            opt: self.opt.clone(),
        }
    }

    /// Restores a state of an RND of the same sizes.
    pub fn restore(&mut self, s: RndState) -> Result<(), LearnError> {
        if s.target.len() != self.target_params.len() || s.params.len() != self.params.len() {
            return Err(LearnError::Checkpoint("RND sizes differ".into()));
        }
        s.opt.validate(self.params.len())?;
        self.target_params.data = s.target;
        self.params.data = s.params;
        self.opt = s.opt;
        Ok(())
    }
}
