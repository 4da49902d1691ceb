//! Optimisers, gradient clipping and target-network copies with PyTorch's exact semantics.
//!
//! Everything works on flat `f32` slices (usually [`crate::Params::data`] and
//! [`crate::Params::grad`], or a sub-range of them), so one optimiser step is one pass over
//! contiguous memory and never allocates: the moment buffers are sized at construction.
//!
//! The arithmetic follows PyTorch's single-tensor (`foreach=False`) CPU code path step by step,
//! so that an f32 run here reproduces a `torch.float32` run to rounding (the fixtures in
//! `tests/fixtures/{adam,rmsprop,sgd}.json` check it within 1e-6 relative, which is all the tests
//! assert; a one-off measurement with torch 2.15 on AVX-512 gave Adam and SGD bit-identical,
//! RMSprop within 1.2e-7). The multiply-adds torch
//! fuses are fused here too (see the kernels section):
//! - hyper-parameters are `f64`, like Python floats; per-step scalars (bias corrections, step
//!   sizes) are computed in `f64` and rounded to `f32` once, as PyTorch does when a Python scalar
//!   meets an f32 tensor;
//! - weight decay is the classic L2 term added to the gradient (`grad + wd·param`), not AdamW;
//! - Adam: `m ← lerp(m, g, 1−β₁)`, `v ← β₂·v + (1−β₂)·g²`,
//!   `p ← p − (lr/(1−β₁ᵗ))·m / (√v/√(1−β₂ᵗ) + ε)`;
//! - RMSprop (momentum 0, not centred): `s ← α·s + (1−α)·g²`, `p ← p − lr·g/(√s + ε)`;
//! - SGD (dampening 0, no Nesterov): the momentum buffer starts as the first gradient, then
//!   `b ← μ·b + g`; `p ← p − lr·b`.
//!
//! Warm-up (e.g. PPO's first 50 000 steps at ×0.01) is a learning-rate multiplier
//! ([`Optimizer::set_lr_scale`]) on top of the configured rate, so that checkpoints keep the
//! configured value and the schedule separately.
//!
//! Difference from PyTorch, on purpose: [`clip_grad_norm`] leaves the gradients untouched when
//! their norm is NaN or infinite (PyTorch multiplies them by NaN); it returns the non-finite
//! norm so the caller can skip the step and report it.

use serde::{Deserialize, Serialize};

use crate::NnError;

/// A first-order optimiser over one flat parameter slice, as the learners drive it.
pub trait Optimizer {
    /// One update of `params` from `grads` (both of the length given at construction).
    /// Panics on a length mismatch: slice lengths come from the model, never from user input.
    fn step(&mut self, params: &mut [f32], grads: &[f32]);
    /// The configured learning rate (without the multiplier).
    fn lr(&self) -> f64;
    /// Changes the configured learning rate (e.g. a decay schedule).
    fn set_lr(&mut self, lr: f64);
    /// The current learning-rate multiplier (1 unless a warm-up set it).
    fn lr_scale(&self) -> f64;
    /// Sets the multiplier; the rate used by [`Optimizer::step`] is `lr() · lr_scale()`.
    fn set_lr_scale(&mut self, scale: f64);
    /// Number of parameters this optimiser's state covers.
    fn len(&self) -> usize;
    /// Whether it covers no parameters.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Number of steps taken (PyTorch's `state['step']`).
    fn steps(&self) -> u64;
    /// Forgets all moments and the step count, keeping the configuration.
    fn reset(&mut self);
    /// One update of a whole store from its accumulated gradients.
    fn step_params(&mut self, params: &mut crate::Params) {
        self.step(&mut params.data, &params.grad)
    }
}

fn check_config(name: &str, value: f64, ok: bool, rule: &str) -> Result<(), NnError> {
    if ok && value.is_finite() {
        Ok(())
    } else {
        Err(NnError::Param {
            name: name.to_string(),
            reason: format!("invalid value {value}: {rule}"),
        })
    }
}

fn check_lens(what: &str, n: usize, params: usize, grads: usize) {
    assert!(
        params == n && grads == n,
        "{what}: optimiser state covers {n} parameters, got {params} parameters and {grads} gradients"
    );
}

fn check_state(what: &str, n: usize, bufs: &[(&str, usize)]) -> Result<(), NnError> {
    for &(name, len) in bufs {
        if len != n {
            return Err(NnError::Shape {
                context: format!("{what} state '{name}'"),
                expected: vec![n],
                got: vec![len],
            });
        }
    }
    Ok(())
}

// ---------------------------------------------------------------------------------------------
// Element-wise kernels
//
// PyTorch's CPU kernels fuse `a + α·b` (add with alpha), `a + s·b·c` (addcmul) and lerp into
// fused multiply-adds, both in their AVX2/AVX-512 loops and (through GCC's contraction) in their
// scalar tails; `a + s·b/c` (addcdiv) is not fused. The kernels below use `mul_add` at exactly
// those places. `mul_add` is exactly rounded on every CPU (a libm call where the hardware lacks
// FMA), so results do not depend on the machine; on x86-64 CPUs with FMA the same kernel is
// compiled a second time with FMA/AVX2 enabled and chosen at run time, so the fused operations
// are single instructions. What remains different from torch is its AVX-512 square root (not
// correctly rounded, ~0.6% of values off by one ulp), which touches RMSprop and Adam at the
// 1e-7 level.

/// Calls `$kernel` through its FMA/AVX2 build when the CPU supports it.
macro_rules! dispatch {
    ($kernel:ident($($arg:expr),* $(,)?)) => {{
        #[cfg(target_arch = "x86_64")]
        {
            if has_fma() {
                // SAFETY: `has_fma` checked that the CPU supports the features the FMA build
                // of the kernel was compiled for.
                unsafe { fma::$kernel($($arg),*) }
            } else {
                $kernel($($arg),*)
            }
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            $kernel($($arg),*)
        }
    }};
}

#[cfg(target_arch = "x86_64")]
fn has_fma() -> bool {
    crate::math::has_avx2()
}

/// The FMA/AVX2 builds of the kernels: the same code, compiled with those features.
#[cfg(target_arch = "x86_64")]
mod fma {
    use super::{AdamCoefs, RmsCoefs, SgdCoefs};

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn adam_kernel(
        p: &mut [f32],
        g: &[f32],
        m: &mut [f32],
        v: &mut [f32],
        k: &AdamCoefs,
    ) {
        super::adam_kernel(p, g, m, v, k)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn rmsprop_kernel(p: &mut [f32], g: &[f32], s: &mut [f32], k: &RmsCoefs) {
        super::rmsprop_kernel(p, g, s, k)
    }

    #[target_feature(enable = "avx2,fma")]
    pub(super) unsafe fn sgd_kernel(p: &mut [f32], g: &[f32], b: &mut [f32], k: &SgdCoefs) {
        super::sgd_kernel(p, g, b, k)
    }
}

/// Per-step scalars of one Adam step, already rounded to f32.
struct AdamCoefs {
    neg_step_size: f32,
    bc2_sqrt: f32,
    w1: f32,
    b2: f32,
    w2: f32,
    eps: f32,
    wd: f32,
    decay: bool,
}

#[inline(always)]
fn adam_kernel(params: &mut [f32], grads: &[f32], m: &mut [f32], v: &mut [f32], k: &AdamCoefs) {
    // torch's lerp switches formula at weight 0.5 to stay exact near both ends.
    let low = k.w1.abs() < 0.5;
    let one_minus_w1 = 1.0 - k.w1;
    for (((p, &g0), m), v) in params
        .iter_mut()
        .zip(grads)
        .zip(m.iter_mut())
        .zip(v.iter_mut())
    {
        let g = if k.decay { p.mul_add(k.wd, g0) } else { g0 };
        *m = if low {
            k.w1.mul_add(g - *m, *m)
        } else {
            (-(g - *m)).mul_add(one_minus_w1, g)
        };
        *v = (k.w2 * g).mul_add(g, *v * k.b2);
        let denom = v.sqrt() / k.bc2_sqrt + k.eps;
        *p += k.neg_step_size * *m / denom;
    }
}

/// Per-step scalars of one RMSprop step.
struct RmsCoefs {
    neg_lr: f32,
    alpha: f32,
    w: f32,
    eps: f32,
    wd: f32,
    decay: bool,
}

#[inline(always)]
fn rmsprop_kernel(params: &mut [f32], grads: &[f32], sq: &mut [f32], k: &RmsCoefs) {
    for ((p, &g0), s) in params.iter_mut().zip(grads).zip(sq.iter_mut()) {
        let g = if k.decay { p.mul_add(k.wd, g0) } else { g0 };
        *s = (k.w * g).mul_add(g, *s * k.alpha);
        let avg = s.sqrt() + k.eps;
        *p += k.neg_lr * g / avg;
    }
}

/// Per-step scalars of one SGD step.
struct SgdCoefs {
    neg_lr: f32,
    mu: f32,
    momentum: bool,
    first: bool,
    wd: f32,
    decay: bool,
}

#[inline(always)]
fn sgd_kernel(params: &mut [f32], grads: &[f32], buf: &mut [f32], k: &SgdCoefs) {
    if !k.momentum {
        for (p, &g0) in params.iter_mut().zip(grads) {
            let g = if k.decay { p.mul_add(k.wd, g0) } else { g0 };
            *p = g.mul_add(k.neg_lr, *p);
        }
    } else {
        for ((p, &g0), b) in params.iter_mut().zip(grads).zip(buf.iter_mut()) {
            let g = if k.decay { p.mul_add(k.wd, g0) } else { g0 };
            // buf.mul_(μ).add_(g, alpha=1): the fused form of b·μ + 1·g is fma(g, 1, b·μ).
            *b = if k.first { g } else { *b * k.mu + g };
            *p = b.mul_add(k.neg_lr, *p);
        }
    }
}

// ---------------------------------------------------------------------------------------------
// Adam

/// Hyper-parameters of [`Adam`]; defaults are `torch.optim.Adam`'s.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct AdamConfig {
    /// Learning rate (default 1e-3).
    pub lr: f64,
    /// First-moment decay β₁ (default 0.9).
    pub beta1: f64,
    /// Second-moment decay β₂ (default 0.999).
    pub beta2: f64,
    /// Denominator term ε, added after the bias-corrected square root (default 1e-8).
    pub eps: f64,
    /// L2 penalty added to the gradient (default 0).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        Self {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

impl AdamConfig {
    /// Rejects what PyTorch rejects (negative rates, betas outside [0, 1)) and non-finite values.
    pub fn validate(&self) -> Result<(), NnError> {
        check_config("adam.lr", self.lr, self.lr >= 0.0, "must be >= 0")?;
        check_config(
            "adam.beta1",
            self.beta1,
            (0.0..1.0).contains(&self.beta1),
            "must be in [0, 1)",
        )?;
        check_config(
            "adam.beta2",
            self.beta2,
            (0.0..1.0).contains(&self.beta2),
            "must be in [0, 1)",
        )?;
        check_config("adam.eps", self.eps, self.eps >= 0.0, "must be >= 0")?;
        check_config(
            "adam.weight_decay",
            self.weight_decay,
            self.weight_decay >= 0.0,
            "must be >= 0",
        )
    }
}

/// Adam (Kingma & Ba) exactly as `torch.optim.Adam(amsgrad=False, foreach=False)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Adam {
    /// The hyper-parameters (the learning rate can change between steps).
    pub config: AdamConfig,
    lr_scale: f64,
    step: u64,
    exp_avg: Vec<f32>,
    exp_avg_sq: Vec<f32>,
}

impl Adam {
    /// State for `n` parameters; fails if the configuration is invalid.
    pub fn new(n: usize, config: AdamConfig) -> Result<Self, NnError> {
        config.validate()?;
        Ok(Self {
            config,
            lr_scale: 1.0,
            step: 0,
            exp_avg: vec![0.0; n],
            exp_avg_sq: vec![0.0; n],
        })
    }

    /// Checks a deserialised checkpoint against the model it is meant for.
    pub fn validate(&self, n: usize) -> Result<(), NnError> {
        self.config.validate()?;
        check_state(
            "adam",
            n,
            &[
                ("exp_avg", self.exp_avg.len()),
                ("exp_avg_sq", self.exp_avg_sq.len()),
            ],
        )
    }

    /// First moments (PyTorch's `exp_avg`).
    pub fn exp_avg(&self) -> &[f32] {
        &self.exp_avg
    }

    /// Second moments (PyTorch's `exp_avg_sq`).
    pub fn exp_avg_sq(&self) -> &[f32] {
        &self.exp_avg_sq
    }
}

impl Optimizer for Adam {
    fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        let n = self.exp_avg.len();
        check_lens("Adam", n, params.len(), grads.len());
        self.step += 1;
        let c = &self.config;
        let t = self.step as f64;
        let lr = c.lr * self.lr_scale;
        let bias_correction1 = 1.0 - c.beta1.powf(t);
        let bias_correction2 = 1.0 - c.beta2.powf(t);
        let neg_step_size = (-(lr / bias_correction1)) as f32;
        let bc2_sqrt = bias_correction2.sqrt() as f32;
        let w1 = (1.0 - c.beta1) as f32;
        let b2 = c.beta2 as f32;
        let w2 = (1.0 - c.beta2) as f32;
        let eps = c.eps as f32;
        let k = AdamCoefs {
            neg_step_size,
            bc2_sqrt,
            w1,
            b2,
            w2,
            eps,
            wd: c.weight_decay as f32,
            decay: c.weight_decay != 0.0,
        };
        dispatch!(adam_kernel(
            params,
            grads,
            &mut self.exp_avg,
            &mut self.exp_avg_sq,
            &k
        ));
    }

    fn lr(&self) -> f64 {
        self.config.lr
    }

    fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    fn lr_scale(&self) -> f64 {
        self.lr_scale
    }

    fn set_lr_scale(&mut self, scale: f64) {
        self.lr_scale = scale;
    }

    fn len(&self) -> usize {
        self.exp_avg.len()
    }

    fn steps(&self) -> u64 {
        self.step
    }

    fn reset(&mut self) {
        self.step = 0;
        self.exp_avg.fill(0.0);
        self.exp_avg_sq.fill(0.0);
    }
}

// ---------------------------------------------------------------------------------------------
// RMSprop

/// Hyper-parameters of [`RmsProp`]; defaults are `torch.optim.RMSprop`'s except `lr`, which
/// defaults to QMIX's 7e-4 (PyTorch's 1e-2 is never used by the thesis).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct RmsPropConfig {
    /// Learning rate (default 7e-4, QMIX's).
    pub lr: f64,
    /// Square-average decay α (default 0.99).
    pub alpha: f64,
    /// Term added after the square root (default 1e-8).
    pub eps: f64,
    /// L2 penalty added to the gradient (default 0).
    pub weight_decay: f64,
}

impl Default for RmsPropConfig {
    fn default() -> Self {
        Self {
            lr: 7e-4,
            alpha: 0.99,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

impl RmsPropConfig {
    /// Rejects what PyTorch rejects and non-finite values.
    pub fn validate(&self) -> Result<(), NnError> {
        check_config("rmsprop.lr", self.lr, self.lr >= 0.0, "must be >= 0")?;
        check_config(
            "rmsprop.alpha",
            self.alpha,
            self.alpha >= 0.0,
            "must be >= 0",
        )?;
        check_config("rmsprop.eps", self.eps, self.eps >= 0.0, "must be >= 0")?;
        check_config(
            "rmsprop.weight_decay",
            self.weight_decay,
            self.weight_decay >= 0.0,
            "must be >= 0",
        )
    }
}

/// RMSprop exactly as `torch.optim.RMSprop(momentum=0, centered=False, foreach=False)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RmsProp {
    /// The hyper-parameters.
    pub config: RmsPropConfig,
    lr_scale: f64,
    step: u64,
    square_avg: Vec<f32>,
}

impl RmsProp {
    /// State for `n` parameters; fails if the configuration is invalid.
    pub fn new(n: usize, config: RmsPropConfig) -> Result<Self, NnError> {
        config.validate()?;
        Ok(Self {
            config,
            lr_scale: 1.0,
            step: 0,
            square_avg: vec![0.0; n],
        })
    }

    /// Checks a deserialised checkpoint against the model it is meant for.
    pub fn validate(&self, n: usize) -> Result<(), NnError> {
        self.config.validate()?;
        check_state("rmsprop", n, &[("square_avg", self.square_avg.len())])
    }

    /// Running averages of squared gradients (PyTorch's `square_avg`).
    pub fn square_avg(&self) -> &[f32] {
        &self.square_avg
    }
}

impl Optimizer for RmsProp {
    fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        let n = self.square_avg.len();
        check_lens("RMSprop", n, params.len(), grads.len());
        self.step += 1;
        let c = &self.config;
        let neg_lr = (-(c.lr * self.lr_scale)) as f32;
        let alpha = c.alpha as f32;
        let w = (1.0 - c.alpha) as f32;
        let eps = c.eps as f32;
        let k = RmsCoefs {
            neg_lr,
            alpha,
            w,
            eps,
            wd: c.weight_decay as f32,
            decay: c.weight_decay != 0.0,
        };
        dispatch!(rmsprop_kernel(params, grads, &mut self.square_avg, &k));
    }

    fn lr(&self) -> f64 {
        self.config.lr
    }

    fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    fn lr_scale(&self) -> f64 {
        self.lr_scale
    }

    fn set_lr_scale(&mut self, scale: f64) {
        self.lr_scale = scale;
    }

    fn len(&self) -> usize {
        self.square_avg.len()
    }

    fn steps(&self) -> u64 {
        self.step
    }

    fn reset(&mut self) {
        self.step = 0;
        self.square_avg.fill(0.0);
    }
}

// ---------------------------------------------------------------------------------------------
// SGD

/// Hyper-parameters of [`Sgd`] (PyTorch has no default rate; 1e-2 here).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SgdConfig {
    /// Learning rate (default 1e-2).
    pub lr: f64,
    /// Heavy-ball momentum μ (default 0 = plain SGD).
    pub momentum: f64,
    /// L2 penalty added to the gradient (default 0).
    pub weight_decay: f64,
}

impl Default for SgdConfig {
    fn default() -> Self {
        Self {
            lr: 1e-2,
            momentum: 0.0,
            weight_decay: 0.0,
        }
    }
}

impl SgdConfig {
    /// Rejects what PyTorch rejects and non-finite values.
    pub fn validate(&self) -> Result<(), NnError> {
        check_config("sgd.lr", self.lr, self.lr >= 0.0, "must be >= 0")?;
        check_config(
            "sgd.momentum",
            self.momentum,
            self.momentum >= 0.0,
            "must be >= 0",
        )?;
        check_config(
            "sgd.weight_decay",
            self.weight_decay,
            self.weight_decay >= 0.0,
            "must be >= 0",
        )
    }
}

/// SGD exactly as `torch.optim.SGD(dampening=0, nesterov=False, foreach=False)`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Sgd {
    /// The hyper-parameters.
    pub config: SgdConfig,
    lr_scale: f64,
    step: u64,
    /// Momentum buffer; empty when momentum is 0 (PyTorch keeps none either).
    momentum_buffer: Vec<f32>,
    n: usize,
}

impl Sgd {
    /// State for `n` parameters; fails if the configuration is invalid.
    pub fn new(n: usize, config: SgdConfig) -> Result<Self, NnError> {
        config.validate()?;
        let buf = if config.momentum != 0.0 { n } else { 0 };
        Ok(Self {
            config,
            lr_scale: 1.0,
            step: 0,
            momentum_buffer: vec![0.0; buf],
            n,
        })
    }

    /// Checks a deserialised checkpoint against the model it is meant for.
    pub fn validate(&self, n: usize) -> Result<(), NnError> {
        self.config.validate()?;
        let want = if self.config.momentum != 0.0 { n } else { 0 };
        check_state("sgd", n, &[("n", self.n)])?;
        check_state(
            "sgd",
            want,
            &[("momentum_buffer", self.momentum_buffer.len())],
        )
    }

    /// The momentum buffer (empty without momentum).
    pub fn momentum_buffer(&self) -> &[f32] {
        &self.momentum_buffer
    }
}

impl Optimizer for Sgd {
    fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        check_lens("SGD", self.n, params.len(), grads.len());
        let c = &self.config;
        let neg_lr = (-(c.lr * self.lr_scale)) as f32;
        let k = SgdCoefs {
            neg_lr,
            mu: c.momentum as f32,
            momentum: c.momentum != 0.0,
            first: self.step == 0,
            wd: c.weight_decay as f32,
            decay: c.weight_decay != 0.0,
        };
        dispatch!(sgd_kernel(params, grads, &mut self.momentum_buffer, &k));
        self.step += 1;
    }

    fn lr(&self) -> f64 {
        self.config.lr
    }

    fn set_lr(&mut self, lr: f64) {
        self.config.lr = lr;
    }

    fn lr_scale(&self) -> f64 {
        self.lr_scale
    }

    fn set_lr_scale(&mut self, scale: f64) {
        self.lr_scale = scale;
    }

    fn len(&self) -> usize {
        self.n
    }

    fn steps(&self) -> u64 {
        self.step
    }

    fn reset(&mut self) {
        self.step = 0;
        self.momentum_buffer.fill(0.0);
    }
}

// ---------------------------------------------------------------------------------------------
// Config-driven choice

/// Which optimiser to build, as written in experiment configs:
/// `{"kind": "adam", "lr": 7e-4, "eps": 1e-5}`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum OptimizerConfig {
    /// `torch.optim.Adam`.
    Adam(AdamConfig),
    /// `torch.optim.RMSprop`.
    RmsProp(RmsPropConfig),
    /// `torch.optim.SGD`.
    Sgd(SgdConfig),
}

impl OptimizerConfig {
    /// Builds the optimiser for `n` parameters.
    pub fn build(&self, n: usize) -> Result<AnyOptimizer, NnError> {
        Ok(match self {
            OptimizerConfig::Adam(c) => AnyOptimizer::Adam(Adam::new(n, c.clone())?),
            OptimizerConfig::RmsProp(c) => AnyOptimizer::RmsProp(RmsProp::new(n, c.clone())?),
            OptimizerConfig::Sgd(c) => AnyOptimizer::Sgd(Sgd::new(n, c.clone())?),
        })
    }
}

/// Any of the optimisers, as one serialisable type for checkpoints of config-chosen learners.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum AnyOptimizer {
    /// Adam state.
    Adam(Adam),
    /// RMSprop state.
    RmsProp(RmsProp),
    /// SGD state.
    Sgd(Sgd),
}

impl AnyOptimizer {
    fn inner(&self) -> &dyn Optimizer {
        match self {
            AnyOptimizer::Adam(o) => o,
            AnyOptimizer::RmsProp(o) => o,
            AnyOptimizer::Sgd(o) => o,
        }
    }

    fn inner_mut(&mut self) -> &mut dyn Optimizer {
        match self {
            AnyOptimizer::Adam(o) => o,
            AnyOptimizer::RmsProp(o) => o,
            AnyOptimizer::Sgd(o) => o,
        }
    }

    /// Checks a deserialised checkpoint against the model it is meant for.
    pub fn validate(&self, n: usize) -> Result<(), NnError> {
        match self {
            AnyOptimizer::Adam(o) => o.validate(n),
            AnyOptimizer::RmsProp(o) => o.validate(n),
            AnyOptimizer::Sgd(o) => o.validate(n),
        }
    }
}

impl Optimizer for AnyOptimizer {
    fn step(&mut self, params: &mut [f32], grads: &[f32]) {
        self.inner_mut().step(params, grads)
    }
    fn lr(&self) -> f64 {
        self.inner().lr()
    }
    fn set_lr(&mut self, lr: f64) {
        self.inner_mut().set_lr(lr)
    }
    fn lr_scale(&self) -> f64 {
        self.inner().lr_scale()
    }
    fn set_lr_scale(&mut self, scale: f64) {
        self.inner_mut().set_lr_scale(scale)
    }
    fn len(&self) -> usize {
        self.inner().len()
    }
    fn steps(&self) -> u64 {
        self.inner().steps()
    }
    fn reset(&mut self) {
        self.inner_mut().reset()
    }
}

// ---------------------------------------------------------------------------------------------
// Gradient clipping and target copies

/// Sum of squares in `f64`: the norm of 10⁵ f32 gradients stays exact to f32 rounding.
fn sum_sq(xs: &[f32]) -> f64 {
    // Four independent accumulators let the compiler vectorise without reassociating.
    let mut acc = [0.0f64; 4];
    let chunks = xs.chunks_exact(4);
    let rest = chunks.remainder();
    for c in chunks {
        for k in 0..4 {
            let x = c[k] as f64;
            acc[k] += x * x;
        }
    }
    let mut s = (acc[0] + acc[1]) + (acc[2] + acc[3]);
    for &x in rest {
        s += (x as f64) * (x as f64);
    }
    s
}

/// Global L2 norm of a gradient vector (what [`clip_grad_norm`] returns).
pub fn grad_norm(grads: &[f32]) -> f32 {
    sum_sq(grads).sqrt() as f32
}

fn clip_coef(total: f32, max_norm: f32) -> Option<f32> {
    if !total.is_finite() {
        return None;
    }
    let coef = max_norm / (total + 1e-6);
    (coef < 1.0).then_some(coef)
}

/// `torch.nn.utils.clip_grad_norm_` over one flat gradient buffer: scales all gradients by
/// `max_norm / (norm + 1e-6)` when that is below 1, and returns the norm before clipping.
/// One global norm over everything given, never per tensor.
pub fn clip_grad_norm(grads: &mut [f32], max_norm: f32) -> f32 {
    let total = grad_norm(grads);
    if let Some(coef) = clip_coef(total, max_norm) {
        for g in grads.iter_mut() {
            *g *= coef;
        }
    }
    total
}

/// [`clip_grad_norm`] over several gradient slices at once (e.g. one agent network and the
/// mixer, which live in different stores): one norm over the union of all of them.
pub fn clip_grad_norm_multi(grads: &mut [&mut [f32]], max_norm: f32) -> f32 {
    let total = grads.iter().map(|g| sum_sq(g)).sum::<f64>().sqrt() as f32;
    if let Some(coef) = clip_coef(total, max_norm) {
        for slice in grads.iter_mut() {
            for g in slice.iter_mut() {
                *g *= coef;
            }
        }
    }
    total
}

/// Copies the online network into the target network (`target.load_state_dict(online)`).
pub fn hard_update(target: &mut [f32], source: &[f32]) {
    assert_eq!(
        target.len(),
        source.len(),
        "hard_update: target and source parameter counts differ"
    );
    target.copy_from_slice(source);
}

/// Polyak averaging `target ← τ·source + (1−τ)·target`, as the seed code's soft update after
/// every QMIX gradient step (τ = 0.005).
pub fn soft_update(target: &mut [f32], source: &[f32], tau: f32) {
    assert_eq!(
        target.len(),
        source.len(),
        "soft_update: target and source parameter counts differ"
    );
    let keep = 1.0 - tau;
    for (t, &s) in target.iter_mut().zip(source) {
        *t = tau * s + keep * *t;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn adam_first_step_moves_each_parameter_by_lr() {
        // With bias correction, step 1 gives m̂ = g, v̂ = g², so Δp = −lr·g/(|g|+ε) ≈ −lr·sign(g).
        let mut opt = Adam::new(3, AdamConfig::default()).unwrap();
        let mut p = [1.0f32, -2.0, 0.5];
        opt.step(&mut p, &[0.3, -4.0, 1e-3]);
        assert!((p[0] - (1.0 - 1e-3)).abs() < 1e-6);
        assert!((p[1] - (-2.0 + 1e-3)).abs() < 1e-6);
        // ε matters only for tiny gradients: 1e-3/(1e-3+1e-8) of a full step.
        assert!((p[2] - (0.5 - 1e-3 * (1e-3 / (1e-3 + 1e-8)))).abs() < 1e-7);
        assert_eq!(opt.steps(), 1);
    }

    #[cfg(target_arch = "x86_64")]
    #[test]
    fn fma_build_and_portable_build_agree_bitwise() {
        if !has_fma() {
            return;
        }
        let n = 1000;
        let g: Vec<f32> = (0..n)
            .map(|i| ((i * 37 % 101) as f32 - 50.0) * 1e-2)
            .collect();
        let p0: Vec<f32> = (0..n)
            .map(|i| ((i * 53 % 97) as f32 - 48.0) * 3e-2)
            .collect();
        let k = AdamCoefs {
            neg_step_size: -1e-3,
            bc2_sqrt: 0.0316,
            w1: 0.1,
            b2: 0.999,
            w2: 0.001,
            eps: 1e-8,
            wd: 0.01,
            decay: true,
        };
        let (mut pa, mut ma, mut va) = (p0.clone(), vec![0.1f32; n], vec![0.2f32; n]);
        let (mut pb, mut mb, mut vb) = (p0.clone(), ma.clone(), va.clone());
        adam_kernel(&mut pa, &g, &mut ma, &mut va, &k);
        // SAFETY: guarded by `has_fma` above.
        unsafe { fma::adam_kernel(&mut pb, &g, &mut mb, &mut vb, &k) };
        assert_eq!((pa, ma, va), (pb, mb, vb));
        let k = RmsCoefs {
            neg_lr: -7e-4,
            alpha: 0.99,
            w: 0.01,
            eps: 1e-5,
            wd: 0.01,
            decay: true,
        };
        let (mut pa, mut sa) = (p0.clone(), vec![0.3f32; n]);
        let (mut pb, mut sb) = (p0.clone(), sa.clone());
        rmsprop_kernel(&mut pa, &g, &mut sa, &k);
        // SAFETY: guarded by `has_fma` above.
        unsafe { fma::rmsprop_kernel(&mut pb, &g, &mut sb, &k) };
        assert_eq!((pa, sa), (pb, sb));
        let k = SgdCoefs {
            neg_lr: -0.05,
            mu: 0.9,
            momentum: true,
            first: false,
            wd: 0.01,
            decay: true,
        };
        let (mut pa, mut ba) = (p0.clone(), vec![0.5f32; n]);
        let (mut pb, mut bb) = (p0.clone(), ba.clone());
        sgd_kernel(&mut pa, &g, &mut ba, &k);
        // SAFETY: guarded by `has_fma` above.
        unsafe { fma::sgd_kernel(&mut pb, &g, &mut bb, &k) };
        assert_eq!((pa, ba), (pb, bb));
    }

    #[test]
    fn lr_scale_multiplies_the_configured_rate() {
        let mut opt = Sgd::new(1, SgdConfig::default()).unwrap();
        opt.set_lr(0.5);
        opt.set_lr_scale(0.01);
        let mut p = [1.0f32];
        opt.step(&mut p, &[2.0]);
        assert!((p[0] - (1.0 - 0.5 * 0.01 * 2.0)).abs() < 1e-7);
        assert_eq!(opt.lr(), 0.5);
        assert_eq!(opt.lr_scale(), 0.01);
    }

    #[test]
    fn invalid_configs_are_errors() {
        let bad = AdamConfig {
            beta1: 1.0,
            ..AdamConfig::default()
        };
        assert!(
            matches!(Adam::new(2, bad), Err(NnError::Param { name, .. }) if name == "adam.beta1")
        );
        let bad = RmsPropConfig {
            lr: f64::NAN,
            ..RmsPropConfig::default()
        };
        assert!(RmsProp::new(2, bad).is_err());
        let bad = SgdConfig {
            momentum: -0.1,
            ..SgdConfig::default()
        };
        assert!(Sgd::new(2, bad).is_err());
    }

    #[test]
    fn clip_scales_to_max_norm_and_reports_the_old_norm() {
        let mut g = [3.0f32, 4.0];
        let n = clip_grad_norm(&mut g, 1.0);
        assert_eq!(n, 5.0);
        let c = 1.0 / (5.0 + 1e-6);
        assert!((g[0] - 3.0 * c).abs() < 1e-7 && (g[1] - 4.0 * c).abs() < 1e-7);
        let mut g = [3.0f32, 4.0];
        assert_eq!(clip_grad_norm(&mut g, 10.0), 5.0);
        assert_eq!(g, [3.0, 4.0]);
    }

    #[test]
    fn clip_leaves_non_finite_gradients_alone() {
        let mut g = [f32::NAN, 1.0];
        assert!(clip_grad_norm(&mut g, 0.1).is_nan());
        assert_eq!(g[1], 1.0);
    }

    #[test]
    fn soft_and_hard_updates() {
        let mut t = [0.0f32, 1.0];
        soft_update(&mut t, &[1.0, 3.0], 0.25);
        assert_eq!(t, [0.25, 1.5]);
        hard_update(&mut t, &[7.0, 8.0]);
        assert_eq!(t, [7.0, 8.0]);
    }
}
