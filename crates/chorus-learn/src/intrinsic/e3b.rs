//! Exploration via elliptical episodic bonuses (thesis eq. 4.3–4.4; Henaff et al., 2022):
//! `b(s_t) = ψ(s_t)ᵀ C_{t−1}⁻¹ ψ(s_t)` with `C_{t−1} = Σ_{i<t} ψ(s_i)ψ(s_i)ᵀ + λI`, `ψ` trained
//! by an inverse-dynamics model. `C⁻¹` is kept directly and updated by Sherman–Morrison
//! (`C⁻¹ ← C⁻¹ − uuᵀ/(1 + ψᵀu)`, `u = C⁻¹ψ`), reset to `I/λ` at every episode start.

use chorus_nn::layers::Mlp;
use chorus_nn::optim::{Adam, AdamConfig};
use chorus_nn::{Params, Tape};
use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

use super::mlp::{authors_mlp, forward_into, masked_mse_step, MlpScratch};
use crate::error::LearnError;

/// Embedding, inverse model and the episode's inverse covariance.
pub struct E3b {
    encoder: Mlp,
    inverse: Mlp,
    /// Encoder then inverse-model parameters (one Adam: the authors' two Adams with one
    /// learning rate over disjoint tensors are the same update).
    pub params: Params,
    opt: Adam,
    tape: Tape,
    ridge: f64,
    /// `C⁻¹`, `[k, k]` row-major, in f64.
    cinv: Vec<f64>,
    u: Vec<f64>,
    scratch: MlpScratch,
    /// Embeddings of the rows of one [`E3b::bonus_rows`] call.
    psi: Vec<f32>,
    mask: Vec<f32>,
}

/// Serialisable state of an [`E3b`] (the episodic `C⁻¹` is not kept: checkpoints are taken
/// between episodes, where it is reset anyway).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct E3bState {
    params: Vec<f32>,
    opt: Adam,
}

impl E3b {
    /// Encoder `MLP(inp → hidden ×(hidden_layers+1) → embed)`, inverse model
    /// `MLP(2·embed → … → act_dim)` (the authors use 1 hidden layer: 3 linears each).
    #[allow(clippy::too_many_arguments)]
    pub fn new(
        inp: usize,
        act_dim: usize,
        embed: usize,
        hidden: usize,
        hidden_layers: usize,
        lr: f64,
        ridge: f64,
        rng: &mut Rng,
    ) -> Result<E3b, LearnError> {
        let mut params = Params::new();
        let encoder = authors_mlp(
            &mut params,
            "e3b.encoder",
            inp,
            hidden,
            hidden_layers,
            embed,
            rng,
        );
        let inverse = authors_mlp(
            &mut params,
            "e3b.inverse",
            2 * embed,
            hidden,
            hidden_layers,
            act_dim,
            rng,
        );
        let opt = Adam::new(
            params.len(),
            AdamConfig {
                lr,
                ..AdamConfig::default()
            },
        )?;
        let mut e = E3b {
            encoder,
            inverse,
            params,
            opt,
            tape: Tape::new(),
            ridge,
            cinv: vec![0.0; embed * embed],
            u: vec![0.0; embed],
            scratch: MlpScratch::default(),
            psi: Vec::new(),
            mask: Vec::new(),
        };
        e.reset();
        Ok(e)
    }

    fn embed(&self) -> usize {
        self.u.len()
    }

    /// `C⁻¹ ← I/λ` (episode start).
    pub fn reset(&mut self) {
        let k = self.embed();
        self.cinv.fill(0.0);
        for i in 0..k {
            self.cinv[i * k + i] = 1.0 / self.ridge;
        }
    }

    /// The current `C⁻¹` (`[k, k]`).
    pub fn inverse_covariance(&self) -> &[f64] {
        &self.cinv
    }

    /// `I/λ`, the `C⁻¹` of an episode that has seen nothing (`[k, k]`).
    pub fn fresh_inverse_covariance(&self) -> Vec<f64> {
        let k = self.embed();
        let mut c = vec![0.0; k * k];
        for i in 0..k {
            c[i * k + i] = 1.0 / self.ridge;
        }
        c
    }

    /// Exchanges the episode's `C⁻¹` with `other` (same size), so that one module serves
    /// several episodes running side by side (the on-policy loop's environment copies).
    pub fn swap_inverse_covariance(&mut self, other: &mut Vec<f64>) {
        debug_assert_eq!(other.len(), self.cinv.len());
        std::mem::swap(&mut self.cinv, other);
    }

    /// `b = ψᵀC⁻¹ψ` for an embedding `ψ` (eq. 4.3), then adds `ψψᵀ` to `C` (Sherman–Morrison).
    pub fn bonus_of_embedding(&mut self, psi: &[f32]) -> f32 {
        let k = self.embed();
        for i in 0..k {
            let row = &self.cinv[i * k..(i + 1) * k];
            self.u[i] = row.iter().zip(psi).map(|(c, &p)| c * p as f64).sum();
        }
        let b: f64 = self.u.iter().zip(psi).map(|(u, &p)| u * p as f64).sum();
        let scale = 1.0 / (1.0 + b);
        for i in 0..k {
            let ui = self.u[i] * scale;
            let row = &mut self.cinv[i * k..(i + 1) * k];
            for (c, uj) in row.iter_mut().zip(&self.u) {
                *c -= ui * uj;
            }
        }
        b as f32
    }

    /// The bonus of one observation row: embeds it, then [`E3b::bonus_of_embedding`].
    pub fn bonus(&mut self, x: &[f32]) -> f32 {
        let mut out = [0.0];
        self.bonus_rows(x, 1, &mut out);
        out[0]
    }

    /// [`E3b::bonus`] of the `rows` rows of `x: [rows, inp]` in order (each row's bonus sees
    /// the rows before it in `C`), into `out[..rows]`: one batched forward of the encoder,
    /// then the sequential Sherman–Morrison updates.
    pub fn bonus_rows(&mut self, x: &[f32], rows: usize, out: &mut [f32]) {
        let k = self.embed();
        let mut psi = std::mem::take(&mut self.psi);
        self.embed_rows(x, rows, &mut psi);
        for (r, o) in out[..rows].iter_mut().enumerate() {
            *o = self.bonus_of_embedding(&psi[r * k..(r + 1) * k]);
        }
        self.psi = psi;
    }

    /// `ψ` of the `rows` rows of `x: [rows, inp]` (one batched forward), into `psi`
    /// (`[rows, k]`, overwritten; pass the same buffer each time to reuse its allocation).
    pub fn embed_rows(&mut self, x: &[f32], rows: usize, psi: &mut Vec<f32>) {
        let mut s = std::mem::take(&mut self.scratch);
        let inp = self.encoder.layers[0].inp;
        let out = forward_into(&self.params, &self.encoder, &x[..rows * inp], rows, &mut s);
        psi.clear();
        psi.extend_from_slice(out);
        self.scratch = s;
    }

    /// One Adam step of the inverse-dynamics loss: `MSE(g([ψ(s_t), ψ(s_{t+1})]), one-hot a_t)`
    /// over the valid steps (the authors' MSE on raw outputs, not cross-entropy). `obs` is
    /// `[T+1, B, inp]`, `actions` `[T, B, act_dim]` one-hot, `mask` `[T, B]`.
    pub fn train(
        &mut self,
        obs: &[f32],
        actions: &[f32],
        mask: &[f32],
        t: usize,
        b: usize,
    ) -> Result<f32, LearnError> {
        let inp = self.encoder.layers[0].inp;
        let a = self.inverse.layers.last().map_or(0, |l| l.out);
        let k = self.embed();
        let rows = t * b;
        self.mask.clear();
        for &m in &mask[..rows] {
            self.mask.extend(std::iter::repeat_n(m, a));
        }
        let tp = &mut self.tape;
        tp.reset();
        let x = tp.input(&obs[..(t + 1) * b * inp], &[t + 1, b, inp]);
        let psi = self.encoder.forward(tp, &self.params, x); // [T+1, B, k]
        let now = tp.rows(psi, 0, t);
        let now = tp.reshape(now, &[rows, k]);
        let next = tp.rows(psi, 1, t + 1);
        let next = tp.reshape(next, &[rows, k]);
        let pair = tp.concat(&[now, next]);
        let pred = self.inverse.forward(tp, &self.params, pair);
        let target = tp.input(&actions[..rows * a], &[rows, a]);
        let mv = tp.input(&self.mask, &[rows, a]);
        masked_mse_step(
            tp,
            pred,
            target,
            mv,
            &mut self.params,
            &mut self.opt,
            "E3B inverse-dynamics loss",
        )
    }

    /// The state, for a checkpoint.
    pub fn state(&self) -> E3bState {
        E3bState {
            params: self.params.data.clone(),
            opt: self.opt.clone(),
        }
    }

    /// Restores a state of an E3B of the same sizes.
    pub fn restore(&mut self, s: E3bState) -> Result<(), LearnError> {
        if s.params.len() != self.params.len() {
            return Err(LearnError::Checkpoint("E3B sizes differ".into()));
        }
        s.opt.validate(self.params.len())?;
        self.params.data = s.params;
        self.opt = s.opt;
        Ok(())
    }
}
