//! Sum and min segment trees over episode priorities (Schaul et al., 2016): `O(log n)` update,
//! proportional sampling by prefix sum, and the minimum for the importance-weight normaliser.

use serde::{Deserialize, Serialize};

/// A complete binary tree over `capacity` leaves (rounded up to a power of two) holding
/// `p^α` per slot; internal nodes hold the sum and the minimum of their children.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SumTree {
    leaves: usize,
    sum: Vec<f64>,
    min: Vec<f64>,
}

impl SumTree {
    /// A tree of `capacity` slots, all zero (empty slots never get sampled).
    pub fn new(capacity: usize) -> SumTree {
        let leaves = capacity.max(1).next_power_of_two();
        SumTree {
            leaves,
            sum: vec![0.0; 2 * leaves],
            min: vec![f64::INFINITY; 2 * leaves],
        }
    }

    /// Bytes held by the two arrays (the replay's size bound counts them).
    #[cfg(test)]
    pub(crate) fn allocated_bytes(&self) -> u64 {
        8 * (self.sum.capacity() + self.min.capacity()) as u64
    }

    /// Sets slot `i` to `value` (already raised to α).
    pub fn set(&mut self, i: usize, value: f64) {
        let mut k = i + self.leaves;
        self.sum[k] = value;
        self.min[k] = value;
        while k > 1 {
            k /= 2;
            self.sum[k] = self.sum[2 * k] + self.sum[2 * k + 1];
            self.min[k] = self.min[2 * k].min(self.min[2 * k + 1]);
        }
    }

    /// Value of slot `i`.
    pub fn get(&self, i: usize) -> f64 {
        self.sum[i + self.leaves]
    }

    /// Sum over all slots.
    pub fn total(&self) -> f64 {
        self.sum[1]
    }

    /// Minimum over the slots set so far (∞ if none).
    pub fn min(&self) -> f64 {
        self.min[1]
    }

    /// The slot whose prefix-sum interval contains `mass` (`0 ≤ mass < total`), never an
    /// empty (zero) slot when `mass < total`.
    pub fn find(&self, mut mass: f64) -> usize {
        let mut k = 1;
        while k < self.leaves {
            let left = self.sum[2 * k];
            if mass < left || self.sum[2 * k + 1] <= 0.0 {
                k *= 2;
            } else {
                mass -= left;
                k = 2 * k + 1;
            }
        }
        k - self.leaves
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn sums_minimum_and_prefix_search() {
        let mut t = SumTree::new(5);
        for (i, v) in [1.0, 2.0, 0.5, 4.0, 2.5].iter().enumerate() {
            t.set(i, *v);
        }
        assert_eq!(t.total(), 10.0);
        assert_eq!(t.min(), 0.5);
        assert_eq!(t.find(0.0), 0);
        assert_eq!(t.find(0.99), 0);
        assert_eq!(t.find(1.0), 1);
        assert_eq!(t.find(3.2), 2);
        assert_eq!(t.find(3.5), 3);
        assert_eq!(t.find(9.99), 4);
        t.set(3, 0.0);
        assert_eq!(t.total(), 6.0);
        assert_eq!(t.find(3.6), 4);
    }
}
