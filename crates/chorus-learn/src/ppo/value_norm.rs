//! Running normalisation of value targets (MAPPO's `ValueNorm`, seed-code §2.4): the critic
//! predicts normalised returns, GAE works on denormalised values, and the statistics follow a
//! debiased exponential moving average of each minibatch's returns.

use serde::{Deserialize, Serialize};

/// Debiased EMA of the mean and mean square of value targets.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct ValueNorm {
    /// EMA factor β (0.99999 in the MAPPO code).
    pub beta: f64,
    mean: f64,
    mean_sq: f64,
    debias: f64,
}

/// Smallest variance the normaliser divides by (the code's clamp).
const MIN_VAR: f64 = 1e-2;
/// Smallest debiasing term (the code's epsilon).
const MIN_DEBIAS: f64 = 1e-5;

impl ValueNorm {
    /// Empty statistics (mean 0, variance clamped to 0.01 until updated).
    pub fn new(beta: f64) -> ValueNorm {
        ValueNorm {
            beta,
            mean: 0.0,
            mean_sq: 0.0,
            debias: 0.0,
        }
    }

    /// Folds one batch of targets into the statistics.
    pub fn update(&mut self, x: &[f32]) {
        if x.is_empty() {
            return;
        }
        let n = x.len() as f64;
        let m = x.iter().map(|&v| v as f64).sum::<f64>() / n;
        let sq = x.iter().map(|&v| (v as f64) * (v as f64)).sum::<f64>() / n;
        let b = self.beta;
        self.mean = b * self.mean + (1.0 - b) * m;
        self.mean_sq = b * self.mean_sq + (1.0 - b) * sq;
        self.debias = b * self.debias + (1.0 - b);
    }

    /// Debiased `(mean, variance)`.
    pub fn stats(&self) -> (f64, f64) {
        let d = self.debias.max(MIN_DEBIAS);
        let mean = self.mean / d;
        let var = (self.mean_sq / d - mean * mean).max(MIN_VAR);
        (mean, var)
    }

    /// `(x − mean) / std` in place.
    pub fn normalize(&self, x: &mut [f32]) {
        let (m, v) = self.stats();
        let s = v.sqrt();
        for x in x {
            *x = ((*x as f64 - m) / s) as f32;
        }
    }

    /// `x · std + mean` in place.
    pub fn denormalize(&self, x: &mut [f32]) {
        let (m, v) = self.stats();
        let s = v.sqrt();
        for x in x {
            *x = (*x as f64 * s + m) as f32;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn first_update_is_debiased_to_the_batch_statistics() {
        let mut n = ValueNorm::new(0.99999);
        n.update(&[1.0, 3.0, 5.0, 7.0]);
        let (m, v) = n.stats();
        assert!((m - 4.0).abs() < 1e-6, "{m}");
        assert!((v - 5.0).abs() < 1e-5, "{v}"); // population variance of 1,3,5,7
        let mut x = [4.0, 4.0 + 5f32.sqrt()];
        n.normalize(&mut x);
        assert!(x[0].abs() < 1e-5 && (x[1] - 1.0).abs() < 1e-5, "{x:?}");
        n.denormalize(&mut x);
        assert!((x[0] - 4.0).abs() < 1e-5 && (x[1] - 4.0 - 5f32.sqrt()).abs() < 1e-5);
    }

    #[test]
    fn ema_weights_batches_and_clamps_the_variance() {
        let mut n = ValueNorm::new(0.5);
        n.update(&[2.0, 2.0]);
        n.update(&[4.0, 4.0]);
        // mean EMA: 0.5·(0.5·2) + 0.5·4 = 2.5, debias 0.75 -> 10/3
        // mean_sq: 0.5·(0.5·4) + 0.5·16 = 9, /0.75 = 12; var = 12 − 100/9 = 8/9
        let (m, v) = n.stats();
        assert!((m - 10.0 / 3.0).abs() < 1e-12, "{m}");
        assert!((v - 8.0 / 9.0).abs() < 1e-12, "{v}");
        let mut c = ValueNorm::new(0.5);
        c.update(&[3.0, 3.0]);
        assert_eq!(c.stats().1, MIN_VAR);
        // before any update: mean 0, variance clamped, so normalising is x / 0.1
        let mut x = [1.0];
        ValueNorm::new(0.9).normalize(&mut x);
        assert!((x[0] - 10.0).abs() < 1e-5);
    }
}
