//! The Predator-Prey oracle language (thesis §5.4.1; the authors' `_gen_perfect_message`,
//! seed-code §2.4).
//!
//! Vocabulary (token ids): `<SOS>=0, <EOS>=1, Prey=2, Center=3, North=4, South=5, East=6,
//! West=7`. For each prey cell (value exactly 1) of the agent's 5×5 window, in row-major order,
//! the oracle emits `Prey` followed by position words from the prey's *absolute* normalised
//! position `agent_pos + (idx − 2)/(size − 1)`: the row word first (`≤ 0.25` North, `≥ 0.75`
//! South), then the column word (`≤ 0.25` West, `≥ 0.75` East), or `Center` if neither applies.
//! It stops once the message has at least `max_len = 3·max(2, n_preys)` words (6 in every
//! preset), and stores word ids, one EOS and zero padding (`max_len + 1` slots, 7 for the presets).
//!
//! The description is computed from the observation alone, so it works for both observation
//! variants (the ma-gym time feature at index 27 is ignored; in the thesis variant cells holding 2
//! are predators, not preys). The agent's cell is recovered as `round(obs[0]·(H−1))`,
//! `round(obs[1]·(W−1))`, and the thresholds are evaluated exactly on integer cells
//! (`4·row ≤ H−1` for North, `4·row ≥ 3·(H−1)` for South, likewise for columns with `W`): this is
//! the authors' floating-point rule without its rounding error. Both agree on every preset size
//! (5, 7, 9, 15: either no cell lies on a threshold or the arithmetic is exact in binary).
//! The authors' parser uses one `env_size` for both axes; we use `H` for rows and `W` for
//! columns, which is the same on square grids.
//!
//! A hand-made observation with more prey cells than the grid has preys could overflow the message;
//! the last prey's words are then cut at `max_len`.

use chorus_env::Oracle;

/// Token ids of the vocabulary.
pub mod token {
    /// Start of sentence (also the padding id).
    pub const SOS: u32 = 0;
    /// End of sentence.
    pub const EOS: u32 = 1;
    /// "Prey".
    pub const PREY: u32 = 2;
    /// "Center".
    pub const CENTER: u32 = 3;
    /// "North".
    pub const NORTH: u32 = 4;
    /// "South".
    pub const SOUTH: u32 = 5;
    /// "East".
    pub const EAST: u32 = 6;
    /// "West".
    pub const WEST: u32 = 7;
}

/// Every token of the Predator-Prey language, indexed by id.
pub const PREY_VOCAB: [&str; 8] = [
    "<SOS>", "<EOS>", "Prey", "Center", "North", "South", "East", "West",
];

/// The rule-based describer of Predator-Prey observations.
#[derive(Clone, Debug, PartialEq, Eq)]
pub struct PreyOracle {
    h: usize,
    w: usize,
    max_len: usize,
}

impl PreyOracle {
    /// An oracle for an `h × w` grid with `n_preys` preys (`h, w ≥ 2`).
    pub fn new(h: usize, w: usize, n_preys: usize) -> Self {
        Self {
            h: h.max(2),
            w: w.max(2),
            max_len: 3 * n_preys.max(2),
        }
    }

    /// Describes an observation and returns the text, e.g. `"Prey North West"` (allocates; for
    /// display and tests).
    pub fn describe_text(&self, agent_obs: &[f32]) -> String {
        let mut buf = vec![0u32; self.max_len + 1];
        self.describe(agent_obs, &mut buf);
        self.decode(&buf)
    }
}

/// The agent's cell along an axis with `n` cells from its normalised coordinate.
fn cell_of(x: f32, n: usize) -> i64 {
    let v = (x as f64 * (n - 1) as f64).round();
    if v.is_finite() {
        (v as i64).clamp(0, n as i64 - 1)
    } else {
        0
    }
}

impl Oracle for PreyOracle {
    fn vocab(&self) -> &[&'static str] {
        &PREY_VOCAB
    }

    fn max_len(&self) -> usize {
        self.max_len
    }

    fn describe(&self, agent_obs: &[f32], out: &mut [u32]) -> usize {
        let get = |k: usize| agent_obs.get(k).copied().unwrap_or(0.0);
        let row = cell_of(get(0), self.h);
        let col = cell_of(get(1), self.w);
        let (hm1, wm1) = (self.h as i64 - 1, self.w as i64 - 1);
        let cap = self.max_len.min(out.len().saturating_sub(1));
        let mut n = 0usize;
        let mut push = |n: &mut usize, t: u32| {
            if *n < cap {
                out[*n] = t;
                *n += 1;
            }
        };
        for idx in 0..25 {
            if n >= self.max_len {
                break;
            }
            if get(2 + idx) != 1.0 {
                continue;
            }
            let r = row + (idx / 5) as i64 - 2;
            let c = col + (idx % 5) as i64 - 2;
            push(&mut n, token::PREY);
            let mut located = false;
            if 4 * r <= hm1 {
                push(&mut n, token::NORTH);
                located = true;
            } else if 4 * r >= 3 * hm1 {
                push(&mut n, token::SOUTH);
                located = true;
            }
            if 4 * c <= wm1 {
                push(&mut n, token::WEST);
                located = true;
            } else if 4 * c >= 3 * wm1 {
                push(&mut n, token::EAST);
                located = true;
            }
            if !located {
                push(&mut n, token::CENTER);
            }
        }
        if n < out.len() {
            out[n] = token::EOS;
            out[n + 1..].fill(token::SOS);
        }
        n
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A thesis-variant observation on a 9×9 grid: agent at `agent`, window cells `(dr, dc)`
    /// (relative, −2..=2) set to the given values.
    fn obs9(agent: [usize; 2], cells: &[(i64, i64, f32)]) -> Vec<f32> {
        let mut o = vec![0.0; 27];
        o[0] = agent[0] as f32 / 8.0;
        o[1] = agent[1] as f32 / 8.0;
        for &(dr, dc, v) in cells {
            o[2 + ((dr + 2) * 5 + dc + 2) as usize] = v;
        }
        o
    }

    #[test]
    fn sentences_for_chosen_prey_positions_on_9x9() {
        let o = PreyOracle::new(9, 9, 2);
        // Prey at (1,1) seen by the agent at (2,2).
        assert_eq!(
            o.describe_text(&obs9([2, 2], &[(-1, -1, 1.0)])),
            "Prey North West"
        );
        // Prey at (4,4): centre of the map.
        assert_eq!(
            o.describe_text(&obs9([3, 3], &[(1, 1, 1.0)])),
            "Prey Center"
        );
        // Prey at (2,4): row 2 -> 2/8 = 0.25 -> North; col 4 -> nothing.
        assert_eq!(
            o.describe_text(&obs9([4, 4], &[(-2, 0, 1.0)])),
            "Prey North"
        );
        // Prey at (3,6): row 3 -> 0.375 nothing; col 6 -> 0.75 East.
        assert_eq!(o.describe_text(&obs9([4, 5], &[(-1, 1, 1.0)])), "Prey East");
        // Prey at (8,0): South West.
        assert_eq!(
            o.describe_text(&obs9([7, 1], &[(1, -1, 1.0)])),
            "Prey South West"
        );
        // Two preys, row-major: (5,5) first (Center), then (7,7) (South East).
        let two = obs9([6, 6], &[(1, 1, 1.0), (-1, -1, 1.0)]);
        assert_eq!(o.describe_text(&two), "Prey Center Prey South East");
        // None in view: just EOS.
        let mut buf = [9u32; 7];
        assert_eq!(o.describe(&obs9([4, 4], &[]), &mut buf), 0);
        assert_eq!(buf, [1, 0, 0, 0, 0, 0, 0]);
        assert_eq!(o.decode(&buf), "");
    }

    #[test]
    fn token_ids_and_padding() {
        let o = PreyOracle::new(9, 9, 2);
        let mut buf = [9u32; 7];
        let n = o.describe(&obs9([1, 7], &[(-1, 1, 1.0)]), &mut buf);
        // Prey at (0, 8): North East.
        assert_eq!(n, 3);
        assert_eq!(buf, [2, 4, 6, 1, 0, 0, 0]);
        let n = o.describe(&obs9([1, 1], &[(-1, -1, 1.0), (1, 1, 1.0)]), &mut buf);
        assert_eq!(n, 6);
        assert_eq!(buf, [2, 4, 7, 2, 4, 7, 1]);
        assert_eq!(o.max_len(), 6);
        assert_eq!(o.vocab().len(), 8);
    }

    #[test]
    fn agents_marked_two_are_not_preys_and_time_feature_is_ignored() {
        let o = PreyOracle::new(9, 9, 2);
        let mut ob = obs9([4, 4], &[(0, 1, 2.0), (1, 0, 2.0), (2, 2, 1.0)]);
        assert_eq!(o.describe_text(&ob), "Prey South East");
        ob.push(0.37); // ma-gym's time feature
        assert_eq!(o.describe_text(&ob), "Prey South East");
    }

    #[test]
    fn stops_at_max_len_and_never_overflows() {
        let o = PreyOracle::new(9, 9, 2);
        // Three prey cells in a hand-made observation: two Center groups (4 words), then a third
        // group with two position words would reach 7; it is cut at 6.
        let ob = obs9([4, 4], &[(0, -1, 1.0), (0, 1, 1.0), (2, 2, 1.0)]);
        let mut buf = [9u32; 7];
        assert_eq!(o.describe(&ob, &mut buf), 6);
        assert_eq!(buf, [2, 3, 2, 3, 2, 5, 1]);
        // A short output buffer and a short observation do not panic.
        let mut small = [0u32; 2];
        assert_eq!(o.describe(&ob, &mut small), 1);
        assert_eq!(small, [2, 1]);
        assert_eq!(o.describe(&[0.5], &mut buf), 0);
        assert_eq!(o.describe(&[f32::NAN; 27], &mut buf), 0);
    }

    #[test]
    fn fifteen_by_fifteen_thresholds() {
        let o = PreyOracle::new(15, 15, 2);
        let ob = |agent: [usize; 2], dr: i64, dc: i64| {
            let mut v = vec![0.0; 27];
            v[0] = (agent[0] as f64 / 14.0) as f32;
            v[1] = (agent[1] as f64 / 14.0) as f32;
            v[2 + ((dr + 2) * 5 + dc + 2) as usize] = 1.0;
            v
        };
        // Rows 0..=3 are North (3/14 = 0.214), row 4 (0.286) is not; 11..=14 South.
        assert_eq!(o.describe_text(&ob([5, 7], -2, 0)), "Prey North");
        assert_eq!(o.describe_text(&ob([6, 7], -2, 0)), "Prey Center");
        assert_eq!(o.describe_text(&ob([9, 7], 2, 0)), "Prey South");
        assert_eq!(o.describe_text(&ob([9, 7], 1, 0)), "Prey Center");
    }
}
