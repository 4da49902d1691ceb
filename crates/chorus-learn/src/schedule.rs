//! Schedules of the exploration rate ε and of the importance-sampling exponent β.

use serde::{Deserialize, Serialize};

/// A linear ramp from `start` to `end` over `steps` steps, then constant (the authors'
/// `utils/decay.py`: the value reaches `end` at step `steps − 1`).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct LinearSchedule {
    /// Value at step 0.
    pub start: f64,
    /// Value from step `steps − 1` on.
    pub end: f64,
    /// Length of the ramp.
    pub steps: u64,
}

impl LinearSchedule {
    /// The value at step `t`.
    pub fn value(&self, t: u64) -> f64 {
        if self.steps <= 1 || t >= self.steps - 1 {
            return self.end;
        }
        let f = t.min(self.steps - 1) as f64 / (self.steps - 1) as f64;
        self.start + f * (self.end - self.start)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ramps_then_holds() {
        let s = LinearSchedule {
            start: 0.3,
            end: 0.001,
            steps: 11,
        };
        assert_eq!(s.value(0), 0.3);
        assert!((s.value(5) - 0.1505).abs() < 1e-12);
        assert_eq!(s.value(10), 0.001);
        assert_eq!(s.value(1000), 0.001);
        let z = LinearSchedule {
            start: 1.0,
            end: 0.5,
            steps: 0,
        };
        assert_eq!(z.value(0), 0.5);
    }
}
