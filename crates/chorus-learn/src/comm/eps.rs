//! The ε-oracle schedule of the language-augmented agents (thesis §5.4.3, Appendix B.3).
//!
//! In the ε-oracle strategy each agent sends, at every step, the oracle's description with
//! probability ε and its own generated message otherwise; ε decays from 1 to 0 over training so
//! that receivers first learn on reliable messages and speakers then take over.

/// ε at training step `step` of `total`, thesis eq. B.1:
/// `ε(t) = 1 / (1 + exp(−16·(1 − t/T)/σ))^20` with `σ = smooth` (2 in the thesis; the
/// authors' `comm_eps_smooth`, whose code default is 1).
///
/// `t/T` is clamped to `[0, 1]`, so after the planned budget ε stays at its final value
/// (`2^-20` ≈ 9.5e-7, whatever σ); `total = 0` means "no schedule" and gives 0 (agents send
/// their own messages, as at evaluation). Note that ε(0) is not exactly 1 (0.993 for σ = 2):
/// the curve is the authors', not rescaled. `smooth` must be positive (the callers' configs
/// check it).
pub fn eps_oracle(step: u64, total: u64, smooth: f64) -> f64 {
    if total == 0 {
        return 0.0;
    }
    let frac = (step as f64 / total as f64).clamp(0.0, 1.0);
    let z = (-16.0 * (1.0 - frac) / smooth).exp();
    1.0 / (1.0 + z).powi(20)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The values printed in the seed-code notes for σ = 2 (`t/T → ε`).
    const PRINTED: [(f64, f64); 8] = [
        (0.0, 0.993),
        (0.25, 0.95),
        (0.4, 0.85),
        (0.5, 0.70),
        (0.6, 0.45),
        (0.7, 0.18),
        (0.8, 0.025),
        (0.9, 0.0006),
    ];

    #[test]
    fn matches_the_printed_values_for_sigma_2() {
        let total = 1_000_000u64;
        for (frac, want) in PRINTED {
            let got = eps_oracle((frac * total as f64) as u64, total, 2.0);
            if want >= 0.1 {
                // printed to two or three decimals: within half a unit of the last digit
                assert!((got - want).abs() <= 0.005, "t/T = {frac}: {got} vs {want}");
            } else {
                assert!(
                    ((got - want) / want).abs() <= 0.1,
                    "t/T = {frac}: {got} vs {want}"
                );
            }
        }
    }

    #[test]
    fn monotone_non_increasing_and_clamped() {
        for smooth in [0.5, 1.0, 2.0, 4.0] {
            let total = 10_000u64;
            let mut prev = f64::INFINITY;
            for step in (0..=2 * total).step_by(37) {
                let e = eps_oracle(step, total, smooth);
                assert!((0.0..=1.0).contains(&e), "{e}");
                assert!(e <= prev, "not monotone at {step}: {e} > {prev}");
                prev = e;
            }
            assert_eq!(
                eps_oracle(total, total, smooth),
                eps_oracle(3 * total, total, smooth)
            );
        }
        assert_eq!(eps_oracle(5, 0, 2.0), 0.0);
        assert_eq!(eps_oracle(0, 0, 2.0), 0.0);
    }
}
