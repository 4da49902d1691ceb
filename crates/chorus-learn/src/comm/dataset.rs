//! The language dataset the thesis proposes in §5.6.2: language examples kept across updates
//! in a bounded buffer, so that the captioning and CLIP losses train on more diverse data than
//! the latest rollout and can go on after the oracle stops being called (Frozen-K, §5.5.2).
//!
//! An example is one environment step: the joint observation, every agent's actor and critic
//! recurrent state entering that step (zero at an episode start) and the oracle's messages.
//! The update recomputes the encodings from them under the current parameters (one GRU step
//! from the stored state, the usual stored-state approximation of recurrent replay), so the
//! language losses reach the same modules as on the rollout.

use serde::{Deserialize, Serialize};

/// A ring buffer of language examples; the oldest is overwritten once full.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LanguageDataset {
    capacity: usize,
    obs_width: usize,
    hidden_width: usize,
    msg_width: usize,
    obs: Vec<f32>,
    actor: Vec<f32>,
    critic: Vec<f32>,
    messages: Vec<u32>,
    len: usize,
    next: usize,
    inserted: u64,
}

/// One stored example, borrowed.
#[derive(Clone, Copy, Debug)]
pub struct Example<'a> {
    /// Joint observation `[N, stride]`.
    pub obs: &'a [f32],
    /// Actor recurrent states entering the step `[N, H]`.
    pub actor: &'a [f32],
    /// Critic recurrent states entering the step `[N, H]`.
    pub critic: &'a [f32],
    /// The oracle's messages `[N, l]`.
    pub messages: &'a [u32],
}

impl LanguageDataset {
    /// An empty buffer of `capacity` examples of `n_agents` agents with `stride` observation
    /// values, hidden size `hidden` and messages of `msg_len` ids. Storage grows as examples
    /// arrive, up to the capacity.
    pub fn new(
        capacity: usize,
        n_agents: usize,
        stride: usize,
        hidden: usize,
        msg_len: usize,
    ) -> LanguageDataset {
        LanguageDataset {
            capacity,
            obs_width: n_agents * stride,
            hidden_width: n_agents * hidden,
            msg_width: n_agents * msg_len,
            obs: Vec::new(),
            actor: Vec::new(),
            critic: Vec::new(),
            messages: Vec::new(),
            len: 0,
            next: 0,
            inserted: 0,
        }
    }

    /// Stores one example (slices of the widths given to [`LanguageDataset::new`]).
    pub fn push(&mut self, ex: Example<'_>) {
        assert_eq!(ex.obs.len(), self.obs_width, "dataset: observation width");
        assert_eq!(
            ex.actor.len(),
            self.hidden_width,
            "dataset: actor state width"
        );
        assert_eq!(
            ex.critic.len(),
            self.hidden_width,
            "dataset: critic state width"
        );
        assert_eq!(ex.messages.len(), self.msg_width, "dataset: message width");
        if self.capacity == 0 {
            return;
        }
        if self.len < self.capacity {
            self.obs.extend_from_slice(ex.obs);
            self.actor.extend_from_slice(ex.actor);
            self.critic.extend_from_slice(ex.critic);
            self.messages.extend_from_slice(ex.messages);
            self.len += 1;
        } else {
            let k = self.next;
            let (o, h, m) = (self.obs_width, self.hidden_width, self.msg_width);
            self.obs[k * o..(k + 1) * o].copy_from_slice(ex.obs);
            self.actor[k * h..(k + 1) * h].copy_from_slice(ex.actor);
            self.critic[k * h..(k + 1) * h].copy_from_slice(ex.critic);
            self.messages[k * m..(k + 1) * m].copy_from_slice(ex.messages);
        }
        self.next = (self.next + 1) % self.capacity;
        self.inserted += 1;
    }

    /// Example `k` (`k < len`).
    pub fn get(&self, k: usize) -> Example<'_> {
        assert!(k < self.len, "dataset: example {k} of {}", self.len);
        let (o, h, m) = (self.obs_width, self.hidden_width, self.msg_width);
        Example {
            obs: &self.obs[k * o..(k + 1) * o],
            actor: &self.actor[k * h..(k + 1) * h],
            critic: &self.critic[k * h..(k + 1) * h],
            messages: &self.messages[k * m..(k + 1) * m],
        }
    }

    /// Examples stored.
    pub fn len(&self) -> usize {
        self.len
    }

    /// Whether nothing is stored yet.
    pub fn is_empty(&self) -> bool {
        self.len == 0
    }

    /// Examples inserted over the run (overwritten ones included).
    pub fn inserted(&self) -> u64 {
        self.inserted
    }

    /// The most examples it keeps.
    pub fn capacity(&self) -> usize {
        self.capacity
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ex(v: f32) -> (Vec<f32>, Vec<f32>, Vec<f32>, Vec<u32>) {
        (
            vec![v; 2 * 3],
            vec![v + 0.5; 2 * 4],
            vec![-v; 2 * 4],
            vec![v as u32; 2 * 2],
        )
    }

    #[test]
    fn keeps_the_latest_examples_in_a_ring() {
        let mut d = LanguageDataset::new(3, 2, 3, 4, 2);
        assert!(d.is_empty());
        for v in 0..5 {
            let (o, a, c, m) = ex(v as f32);
            d.push(Example {
                obs: &o,
                actor: &a,
                critic: &c,
                messages: &m,
            });
        }
        assert_eq!((d.len(), d.inserted(), d.capacity()), (3, 5, 3));
        // slots: 0 ← 3, 1 ← 4, 2 ← 2
        let firsts: Vec<f32> = (0..3).map(|k| d.get(k).obs[0]).collect();
        assert_eq!(firsts, vec![3.0, 4.0, 2.0]);
        let e = d.get(1);
        assert_eq!(e.actor[7], 4.5);
        assert_eq!(e.critic[0], -4.0);
        assert_eq!(e.messages, &[4, 4, 4, 4]);
    }
}
