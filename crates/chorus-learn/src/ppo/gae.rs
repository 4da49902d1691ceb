//! Generalised advantage estimation (Schulman et al. 2016; thesis §2.5.2, named with eq. 2.52).
//!
//! The MAPPO code treats every `done` as terminal, so an episode cut by the step limit
//! bootstraps nothing. We bootstrap a truncated step from the value of the episode's final
//! observation (what the return of a time-limited episode should do); `bootstrap_truncated =
//! false` reproduces the code.

/// One rollout's inputs, time-major: row `t` holds `k` columns (environments × agents).
pub struct GaeInput<'a> {
    /// `[T, K]` rewards.
    pub rewards: &'a [f32],
    /// `[T + 1, K]` values `V(s_t)` (denormalised); row `T` bootstraps the rollout's end.
    pub values: &'a [f32],
    /// `[T, K]`: 1 where step `t` ended its episode in a terminal state.
    pub terminated: &'a [f32],
    /// `[T, K]`: 1 where step `t` ended its episode by the step limit.
    pub truncated: &'a [f32],
    /// `[T, K]`: `V` of the final observation where `truncated` (ignored elsewhere).
    pub final_values: &'a [f32],
}

/// Writes advantages `A_t = Σ_l (γλ)^l δ_{t+l}` and returns `A_t + V(s_t)` into `[T, K]`
/// buffers, with `δ_t = r_t + γ·V_next − V(s_t)` where `V_next` is 0 after a terminal step,
/// the final observation's value after a truncated one (or 0 if `!bootstrap_truncated`), and
/// `V(s_{t+1})` otherwise; the sum stops at the end of each episode.
pub fn gae(
    inp: &GaeInput,
    k: usize,
    gamma: f32,
    lambda: f32,
    bootstrap_truncated: bool,
    adv: &mut [f32],
    ret: &mut [f32],
) {
    let t_len = inp.rewards.len() / k.max(1);
    assert_eq!(
        inp.values.len(),
        (t_len + 1) * k,
        "gae: values must be [T + 1, K]"
    );
    for c in 0..k {
        let mut acc = 0.0f32;
        for t in (0..t_len).rev() {
            let j = t * k + c;
            let v = inp.values[j];
            let (next, cont) = if inp.terminated[j] > 0.5 {
                (0.0, 0.0)
            } else if inp.truncated[j] > 0.5 {
                let b = if bootstrap_truncated {
                    inp.final_values[j]
                } else {
                    0.0
                };
                (b, 0.0)
            } else {
                (inp.values[j + k], 1.0)
            };
            let delta = inp.rewards[j] + gamma * next - v;
            acc = delta + gamma * lambda * cont * acc;
            adv[j] = acc;
            ret[j] = acc + v;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One column, T = 4: steps 0–1 form an episode that terminates at step 1, steps 2–3 an
    /// episode truncated at step 3. γ = 0.5, λ = 0.5 keep the arithmetic exact.
    #[test]
    fn hand_computed_terminal_and_truncated() {
        let rewards = [1.0, 2.0, 3.0, 4.0];
        let values = [0.5, 1.0, 2.0, 4.0, 100.0];
        let terminated = [0.0, 1.0, 0.0, 0.0];
        let truncated = [0.0, 0.0, 0.0, 1.0];
        let final_values = [0.0, 0.0, 0.0, 8.0];
        let inp = GaeInput {
            rewards: &rewards,
            values: &values,
            terminated: &terminated,
            truncated: &truncated,
            final_values: &final_values,
        };
        let (mut adv, mut ret) = ([0.0; 4], [0.0; 4]);
        gae(&inp, 1, 0.5, 0.5, true, &mut adv, &mut ret);
        // t=3 truncated: δ = 4 + 0.5·8 − 4 = 4; A = 4
        // t=2: δ = 3 + 0.5·4 − 2 = 3; A = 3 + 0.25·4 = 4
        // t=1 terminal: δ = 2 + 0 − 1 = 1; A = 1 (nothing from the next episode)
        // t=0: δ = 1 + 0.5·1 − 0.5 = 1; A = 1 + 0.25·1 = 1.25
        assert_eq!(adv, [1.25, 1.0, 4.0, 4.0]);
        assert_eq!(ret, [1.75, 2.0, 6.0, 8.0]);
        // the authors' code: a time-out bootstraps nothing
        gae(&inp, 1, 0.5, 0.5, false, &mut adv, &mut ret);
        // t=3: δ = 4 − 4 = 0; t=2: δ = 3; A = 3
        assert_eq!(adv, [1.25, 1.0, 3.0, 0.0]);
    }

    /// Without episode ends the last row of `values` bootstraps, and columns are independent.
    #[test]
    fn bootstraps_the_rollout_end_per_column() {
        let rewards = [1.0, 0.0, 1.0, 0.0];
        let values = [0.0, 0.0, 0.0, 0.0, 2.0, 10.0];
        let zeros = [0.0; 4];
        let inp = GaeInput {
            rewards: &rewards,
            values: &values,
            terminated: &zeros,
            truncated: &zeros,
            final_values: &zeros,
        };
        let (mut adv, mut ret) = ([0.0; 4], [0.0; 4]);
        gae(&inp, 2, 0.5, 1.0, true, &mut adv, &mut ret);
        // column 0: t=1 δ = 1 + 0.5·2 = 2; t=0 δ = 1, A = 1 + 0.5·2 = 2
        // column 1: t=1 δ = 0.5·10 = 5; t=0 δ = 0, A = 0.5·5 = 2.5
        assert_eq!(adv, [2.0, 2.5, 2.0, 5.0]);
        assert_eq!(ret, adv);
    }
}
