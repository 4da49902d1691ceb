//! Episode replay (thesis §3.4.4, seed-code §2.1): whole episodes stored once each, padded to
//! the episode limit `T`, sampled uniformly or by priority (Schaul et al., 2016), and copied
//! into time-major training batches with the masks the TD loss needs.
//!
//! Each slot holds `T + 1` observations, `T` actions, per-agent extrinsic and intrinsic rewards
//! (the intrinsic ones are computed once, at collection, as in the authors' code), a terminal
//! flag per step and the episode length. The authors' buffer wrote every episode into N slots
//! (one per agent, seed-code §6); ours stores it once, so `capacity` counts distinct episodes.

mod sumtree;

pub use sumtree::SumTree;

use chorus_rng::Rng;
use serde::{Deserialize, Serialize};

/// Sizes of one stored episode.
#[derive(Clone, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct EpisodeLayout {
    /// Number of agents `N`.
    pub n_agents: usize,
    /// Observation size of each agent.
    pub obs_dims: Vec<usize>,
    /// Action count of each agent.
    pub n_actions: Vec<usize>,
    /// Episode limit `T` (steps); episodes are padded to it.
    pub max_len: usize,
}

impl EpisodeLayout {
    /// `Σ_i obs_dims[i]`: one row of the joint observation (the mixer's state, JIM's input).
    pub fn joint_obs(&self) -> usize {
        self.obs_dims.iter().sum()
    }
    fn obs_per_step(&self) -> usize {
        self.joint_obs()
    }
}

/// One episode being collected (caller-owned, reused: `clear` keeps the allocation).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeBuf {
    /// `[len + 1, Σ obs]`: joint observations, agent after agent.
    pub obs: Vec<f32>,
    /// `[len, N]`.
    pub actions: Vec<u32>,
    /// `[len, N]` extrinsic rewards.
    pub r_ext: Vec<f32>,
    /// `[len, N]` intrinsic rewards (unweighted).
    pub r_int: Vec<f32>,
    /// `[len]`: 1 where the step ended in a terminal state (no bootstrap).
    pub terminal: Vec<f32>,
}

impl EpisodeBuf {
    /// An empty episode with room for `layout`'s longest one.
    pub fn new(layout: &EpisodeLayout) -> EpisodeBuf {
        let t = layout.max_len;
        let n = layout.n_agents;
        EpisodeBuf {
            obs: Vec::with_capacity((t + 1) * layout.obs_per_step()),
            actions: Vec::with_capacity(t * n),
            r_ext: Vec::with_capacity(t * n),
            r_int: Vec::with_capacity(t * n),
            terminal: Vec::with_capacity(t),
        }
    }

    /// Forgets the content, keeps the memory.
    pub fn clear(&mut self) {
        self.obs.clear();
        self.actions.clear();
        self.r_ext.clear();
        self.r_int.clear();
        self.terminal.clear();
    }

    /// Number of steps recorded.
    pub fn len(&self) -> usize {
        self.terminal.len()
    }

    /// Whether no step is recorded yet.
    pub fn is_empty(&self) -> bool {
        self.terminal.is_empty()
    }
}

/// How episodes are drawn.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum Sampling {
    /// Uniform, with replacement (the authors' `RecReplayBuffer`).
    Uniform,
    /// Proportional prioritisation.
    Prioritised {
        /// Priority exponent α (0.6).
        alpha: f64,
        /// Weight of the maximum in the new priority `ν·max|δ| + (1−ν)·mean|δ|` (0.9).
        nu: f64,
        /// Added to every priority so no episode gets probability 0 (1e-6).
        eps: f64,
    },
}

/// A fixed-capacity FIFO store of whole episodes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpisodeReplay {
    layout: EpisodeLayout,
    capacity: usize,
    sampling: Sampling,
    obs: Vec<f32>,
    actions: Vec<u32>,
    r_ext: Vec<f32>,
    r_int: Vec<f32>,
    terminal: Vec<f32>,
    lens: Vec<u32>,
    next: usize,
    size: usize,
    tree: Option<SumTree>,
    max_priority: f64,
}

/// Indices and importance weights of one sample.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Sample {
    /// Slots drawn (with replacement).
    pub slots: Vec<usize>,
    /// Importance-sampling weights `(P(i)·n)^−β / max_j (P(j)·n)^−β` (1 for uniform).
    pub weights: Vec<f32>,
}

/// A training batch of `B` episodes, time-major, all padded to `T` (caller-owned, refilled).
#[derive(Clone, Debug, Default)]
pub struct Batch {
    /// `B`.
    pub size: usize,
    /// `T`.
    pub max_len: usize,
    /// Per agent `[T + 1, B, obs_i]`.
    pub obs: Vec<Vec<f32>>,
    /// `[T + 1, B, Σ obs]`: the joint observation (QMIX's state, JIM's input).
    pub joint: Vec<f32>,
    /// Per agent `[T, B]` action indices.
    pub actions: Vec<Vec<u32>>,
    /// Per agent `[T, B]` extrinsic rewards.
    pub r_ext: Vec<Vec<f32>>,
    /// Per agent `[T, B]` intrinsic rewards.
    pub r_int: Vec<Vec<f32>>,
    /// `[T, B]`: 1 where step `t` is terminal (its target does not bootstrap).
    pub terminal: Vec<f32>,
    /// `[T, B]`: 1 for real steps, 0 for padding.
    pub mask: Vec<f32>,
    /// `[T + 1, B]`: 1 for the observations that exist (`t ≤ len`).
    pub obs_mask: Vec<f32>,
    /// `[B]` importance weights.
    pub weights: Vec<f32>,
    /// `[B]` episode lengths.
    pub lens: Vec<usize>,
}

impl EpisodeReplay {
    /// Bytes an [`EpisodeReplay::new`] of `capacity` episodes allocates, at most (`None` past
    /// `u64`): exact but for the sum tree, counted at its largest (at most 64 bytes per episode
    /// over; uniform sampling has no tree).
    pub fn bytes_for(layout: &EpisodeLayout, capacity: usize) -> Option<u64> {
        let (t, n, o) = (
            layout.max_len as u64,
            layout.n_agents as u64,
            layout.obs_per_step() as u64,
        );
        let per_episode = (t + 1)
            .checked_mul(o)?
            .checked_mul(4)?
            // u32 actions, f32 extrinsic and intrinsic rewards
            .checked_add(t.checked_mul(n)?.checked_mul(4 + 4 + 4)?)?
            // f32 terminal flags
            .checked_add(t.checked_mul(4)?)?
            // the u32 length; the sum tree's two f64 arrays of 2·leaves, leaves < 2·capacity
            .checked_add(4 + 64)?;
        per_episode.checked_mul(capacity as u64)
    }

    /// An empty store of `capacity` episodes.
    pub fn new(layout: EpisodeLayout, capacity: usize, sampling: Sampling) -> EpisodeReplay {
        let (t, n, o) = (layout.max_len, layout.n_agents, layout.obs_per_step());
        let tree = match sampling {
            Sampling::Uniform => None,
            Sampling::Prioritised { .. } => Some(SumTree::new(capacity)),
        };
        EpisodeReplay {
            obs: vec![0.0; capacity * (t + 1) * o],
            actions: vec![0; capacity * t * n],
            r_ext: vec![0.0; capacity * t * n],
            r_int: vec![0.0; capacity * t * n],
            terminal: vec![0.0; capacity * t],
            lens: vec![0; capacity],
            layout,
            capacity,
            sampling,
            next: 0,
            size: 0,
            tree,
            max_priority: 1.0,
        }
    }

    /// Sizes of the stored episodes.
    pub fn layout(&self) -> &EpisodeLayout {
        &self.layout
    }

    /// Episodes held.
    pub fn len(&self) -> usize {
        self.size
    }

    /// Whether nothing is stored.
    pub fn is_empty(&self) -> bool {
        self.size == 0
    }

    /// Capacity in episodes.
    pub fn capacity(&self) -> usize {
        self.capacity
    }

    /// Stores one finished episode (overwriting the oldest when full); a new episode gets the
    /// largest priority seen so far. Returns its slot.
    pub fn push(&mut self, ep: &EpisodeBuf) -> usize {
        let (t, n, o) = (
            self.layout.max_len,
            self.layout.n_agents,
            self.layout.obs_per_step(),
        );
        let len = ep.len();
        assert!(len <= t, "episode of {len} steps > limit {t}");
        assert_eq!(ep.obs.len(), (len + 1) * o, "episode observations");
        let s = self.next;
        let obs = &mut self.obs[s * (t + 1) * o..(s + 1) * (t + 1) * o];
        obs[..ep.obs.len()].copy_from_slice(&ep.obs);
        obs[ep.obs.len()..].fill(0.0);
        let acts = &mut self.actions[s * t * n..(s + 1) * t * n];
        acts[..len * n].copy_from_slice(&ep.actions);
        acts[len * n..].fill(0);
        for (dst, src) in [
            (&mut self.r_ext[s * t * n..(s + 1) * t * n], &ep.r_ext),
            (&mut self.r_int[s * t * n..(s + 1) * t * n], &ep.r_int),
        ] {
            dst[..len * n].copy_from_slice(src);
            dst[len * n..].fill(0.0);
        }
        let term = &mut self.terminal[s * t..(s + 1) * t];
        term[..len].copy_from_slice(&ep.terminal);
        term[len..].fill(0.0);
        self.lens[s] = len as u32;
        if let (Some(tree), Sampling::Prioritised { alpha, .. }) = (&mut self.tree, &self.sampling)
        {
            tree.set(s, self.max_priority.powf(*alpha));
        }
        self.next = (s + 1) % self.capacity;
        self.size = (self.size + 1).min(self.capacity);
        s
    }

    /// Probability of drawing `slot` (for tests and diagnostics).
    pub fn probability(&self, slot: usize) -> f64 {
        match &self.tree {
            None => 1.0 / self.size as f64,
            Some(t) => t.get(slot) / t.total(),
        }
    }

    /// Draws `b` episodes with replacement; `beta` is the importance-sampling exponent.
    pub fn sample(&self, b: usize, beta: f64, rng: &mut Rng, out: &mut Sample) {
        assert!(self.size > 0, "sample from an empty replay");
        out.slots.clear();
        out.weights.clear();
        match &self.tree {
            None => {
                for _ in 0..b {
                    out.slots.push(rng.index(self.size));
                    out.weights.push(1.0);
                }
            }
            Some(tree) => {
                let total = tree.total();
                let n = self.size as f64;
                let max_w = (tree.min() / total * n).powf(-beta);
                for _ in 0..b {
                    let mass = rng.f64() * total;
                    let s = tree.find(mass).min(self.size - 1);
                    let p = tree.get(s) / total;
                    out.slots.push(s);
                    out.weights.push(((p * n).powf(-beta) / max_w) as f32);
                }
            }
        }
    }

    /// New priorities from each sampled episode's absolute TD errors over its valid steps:
    /// `ν·max|δ| + (1−ν)·mean|δ| + ε` (no-op for uniform sampling).
    pub fn update_priorities(&mut self, slots: &[usize], abs_td: &[f32], mask: &[f32]) {
        let Sampling::Prioritised { alpha, nu, eps } = self.sampling else {
            return;
        };
        let b = slots.len();
        let t = self.layout.max_len;
        let tree = self.tree.as_mut().expect("prioritised replay has a tree");
        for (k, &s) in slots.iter().enumerate() {
            let (mut mx, mut sum, mut cnt) = (0.0f64, 0.0f64, 0.0f64);
            for step in 0..t {
                if mask[step * b + k] > 0.0 {
                    let d = abs_td[step * b + k] as f64;
                    mx = mx.max(d);
                    sum += d;
                    cnt += 1.0;
                }
            }
            let mean = if cnt > 0.0 { sum / cnt } else { 0.0 };
            let p = nu * mx + (1.0 - nu) * mean + eps;
            self.max_priority = self.max_priority.max(p);
            tree.set(s, p.powf(alpha));
        }
    }

    /// Copies the sampled episodes into `batch` (time-major, padded).
    pub fn fill(&self, sample: &Sample, batch: &mut Batch) {
        let l = &self.layout;
        let (t, n, o) = (l.max_len, l.n_agents, l.obs_per_step());
        let b = sample.slots.len();
        batch.size = b;
        batch.max_len = t;
        batch.obs.resize_with(n, Vec::new);
        batch.actions.resize_with(n, Vec::new);
        batch.r_ext.resize_with(n, Vec::new);
        batch.r_int.resize_with(n, Vec::new);
        for i in 0..n {
            batch.obs[i].resize((t + 1) * b * l.obs_dims[i], 0.0);
            batch.actions[i].resize(t * b, 0);
            batch.r_ext[i].resize(t * b, 0.0);
            batch.r_int[i].resize(t * b, 0.0);
        }
        batch.joint.resize((t + 1) * b * o, 0.0);
        batch.terminal.resize(t * b, 0.0);
        batch.mask.resize(t * b, 0.0);
        batch.obs_mask.resize((t + 1) * b, 0.0);
        batch.weights.clear();
        batch.weights.extend_from_slice(&sample.weights);
        batch.lens.clear();
        for (k, &s) in sample.slots.iter().enumerate() {
            let len = self.lens[s] as usize;
            batch.lens.push(len);
            let src = &self.obs[s * (t + 1) * o..(s + 1) * (t + 1) * o];
            for step in 0..=t {
                let row = &src[step * o..(step + 1) * o];
                batch.joint[(step * b + k) * o..(step * b + k + 1) * o].copy_from_slice(row);
                let mut off = 0;
                for i in 0..n {
                    let d = l.obs_dims[i];
                    batch.obs[i][(step * b + k) * d..(step * b + k + 1) * d]
                        .copy_from_slice(&row[off..off + d]);
                    off += d;
                }
                batch.obs_mask[step * b + k] = if step <= len { 1.0 } else { 0.0 };
            }
            for step in 0..t {
                let j = step * b + k;
                for i in 0..n {
                    let src = s * t * n + step * n + i;
                    batch.actions[i][j] = self.actions[src];
                    batch.r_ext[i][j] = self.r_ext[src];
                    batch.r_int[i][j] = self.r_int[src];
                }
                batch.terminal[j] = self.terminal[s * t + step];
                batch.mask[j] = if step < len { 1.0 } else { 0.0 };
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The size check before allocation relies on `bytes_for` bounding what `new` allocates.
    #[test]
    fn bytes_for_bounds_the_allocated_store() {
        let layout = EpisodeLayout {
            n_agents: 3,
            obs_dims: vec![3, 5, 2],
            n_actions: vec![4, 4, 2],
            max_len: 7,
        };
        for cap in [1usize, 5, 1000, 1025] {
            let r = EpisodeReplay::new(
                layout.clone(),
                cap,
                Sampling::Prioritised {
                    alpha: 0.6,
                    nu: 0.9,
                    eps: 1e-6,
                },
            );
            let bytes = |n: usize, size: usize| (n * size) as u64;
            let tree = r.tree.as_ref().unwrap().allocated_bytes();
            let allocated = bytes(r.obs.capacity(), 4)
                + bytes(r.actions.capacity(), 4)
                + bytes(r.r_ext.capacity(), 4)
                + bytes(r.r_int.capacity(), 4)
                + bytes(r.terminal.capacity(), 4)
                + bytes(r.lens.capacity(), 4)
                + tree;
            let bound = EpisodeReplay::bytes_for(&layout, cap).unwrap();
            assert!(
                allocated <= bound && bound <= allocated + 32 * cap as u64,
                "capacity {cap}: allocated {allocated}, bound {bound}"
            );
        }
        assert_eq!(EpisodeReplay::bytes_for(&layout, usize::MAX), None);
    }
}
