//! The particle-physics core shared by every particle world.
//!
//! Two code bases define "MPE physics" and they differ in small ways that change trajectories,
//! so every difference is a parameter here rather than a fork of the code:
//!
//! * **Integration order** ([`Integration`]). The original OpenAI MPE (and the authors' vendored
//!   copy used by the thesis' tasks, seed-code §1.2) damps, adds the force, clamps the speed,
//!   checks the walls and only then moves with the *new* velocity. `mpe2`/PettingZoo (peer-envs
//!   §6) moves first with the *old* velocity, then damps, adds the force and clamps.
//! * **Contact denominator** ([`ContactDenominator`]): `Δ/dist` (OpenAI, `mpe2`) or
//!   `Δ/(dist + 1e-6)` (the authors' copy).
//! * **Walls** ([`WallRule`]): none (the standard scenarios), the blocking walls of the authors'
//!   `Walled_World` (coordinated placement, seed-code §1.3) or the clamp of `PushWorld` (box
//!   pushing, seed-code §1.4).
//!
//! All state is `f64` and every expression keeps numpy's evaluation order, so trajectories follow
//! `mpe2`'s float64 ones (`tests/peer_mpe2.rs`: positions and velocities within 1e-9,
//! observations and rewards within 1e-5, relative above 1); observations are cast to `f32`
//! by the scenarios.
//! Contacts are evaluated for entity pairs `a < b` in entity order, so each entity accumulates
//! its contact forces in ascending order of the other entity's index, as in the Python loop.
//! Stepping allocates nothing: the force buffers are sized when the world is built.

/// One particle: an agent, a landmark or a pushable object.
#[derive(Clone, Debug, PartialEq)]
pub struct Entity {
    /// Position (metres).
    pub pos: [f64; 2],
    /// Velocity (metres per second).
    pub vel: [f64; 2],
    /// Radius, used for contacts, walls and drawing.
    pub size: f64,
    /// Mass; forces are divided by it.
    pub mass: f64,
    /// Whether the entity integrates forces (agents, pushed objects) or stays put (landmarks).
    pub movable: bool,
    /// Whether the entity takes part in contact forces.
    pub collide: bool,
    /// Optional speed clamp applied after the force.
    pub max_speed: Option<f64>,
    /// Drawing colour, RGB in `[0, 1]` (the MPE convention; some tasks also observe it).
    pub color: [f64; 3],
}

impl Entity {
    /// A movable, colliding particle at rest at the origin (an MPE agent's defaults).
    pub fn agent(size: f64, mass: f64) -> Self {
        Self {
            pos: [0.0; 2],
            vel: [0.0; 2],
            size,
            mass,
            movable: true,
            collide: true,
            max_speed: None,
            color: [0.25, 0.25, 0.25],
        }
    }

    /// A fixed particle that no contact touches (an MPE landmark as every scenario here uses it).
    pub fn landmark(size: f64) -> Self {
        Self {
            pos: [0.0; 2],
            vel: [0.0; 2],
            size,
            mass: 1.0,
            movable: false,
            collide: false,
            max_speed: None,
            color: [0.25, 0.25, 0.25],
        }
    }
}

/// Order of the velocity and position updates within one step.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Integration {
    /// OpenAI MPE and the authors' copy: `v ← v(1−damping)`, `v += F/m·dt`, clamp speed,
    /// walls, `p += v·dt` (new velocity).
    Original,
    /// `mpe2`/PettingZoo/JaxMARL: `p += v·dt` (old velocity), then `v ← v(1−damping)`,
    /// `v += F/m·dt`, clamp speed. The first step of an episode therefore never moves anything.
    Mpe2,
}

/// Denominator of the contact force's direction `Δ/·`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ContactDenominator {
    /// `Δ/dist` (OpenAI MPE, `mpe2`): NaN for coincident colliders, as in Python.
    Dist,
    /// `Δ/(dist + 1e-6)` (the authors' vendored copy): finite for coincident colliders.
    DistPlusEpsilon,
}

/// How the `[-1, 1]²` arena's walls act on movable entities.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum WallRule {
    /// No walls: entities may leave any region (the standard MPE scenarios).
    None,
    /// The authors' `Walled_World` (coordinated placement): four walls at x = −1, x = +1,
    /// y = −1, y = +1, checked in that order. A wall at `w` on axis `o` acts only on an entity
    /// strictly on one side of it: if `p[o] > w` and `temp[o] − size < w`, or `p[o] < w` and
    /// `temp[o] + size > w`, where `temp = p + v·dt`, it sets `v[o] = 0` and `p[o] = w ± size`.
    Blocking,
    /// The authors' `PushWorld` (box pushing): on each axis, if `temp − size < −1` set `v = 0`
    /// and `p = −1 + size`; then if `temp + size > 1` set `v = 0` and `p = 1 − size`.
    Clamp,
}

/// The constants of a world.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct WorldParams {
    /// Time step (seconds).
    pub dt: f64,
    /// Fraction of the velocity lost per step.
    pub damping: f64,
    /// Contact stiffness.
    pub contact_force: f64,
    /// Softness `k` of the softplus penetration.
    pub contact_margin: f64,
    /// Contact direction denominator.
    pub contact_denominator: ContactDenominator,
    /// Update order.
    pub integration: Integration,
    /// Arena walls.
    pub walls: WallRule,
}

impl WorldParams {
    /// `mpe2` 1.1.1's world (peer-envs §6): dt 0.1, damping 0.25, contact 100 / 1e-3, `Δ/dist`,
    /// position-first order, no walls.
    pub fn mpe2() -> Self {
        Self {
            dt: 0.1,
            damping: 0.25,
            contact_force: 100.0,
            contact_margin: 1e-3,
            contact_denominator: ContactDenominator::Dist,
            integration: Integration::Mpe2,
            walls: WallRule::None,
        }
    }

    /// The authors' vendored MPE world as the thesis' tasks configure it (seed-code §1.2–1.4):
    /// dt 0.1, damping 0.8, contact 100 / 5e-3, `Δ/(dist + 1e-6)`, original order, with `walls`.
    pub fn thesis(walls: WallRule) -> Self {
        Self {
            dt: 0.1,
            damping: 0.8,
            contact_force: 100.0,
            contact_margin: 5e-3,
            contact_denominator: ContactDenominator::DistPlusEpsilon,
            integration: Integration::Original,
            walls,
        }
    }
}

/// numpy's `logaddexp(0, z)`, with its exact branch structure (`tests/physics.rs` checks the
/// branches, and `softplus(−2)` within 1e-15):
/// `ln 2` at `z == 0`, `log1p(exp(z))` for `z < 0`, `z + log1p(exp(−z))` for `z > 0`.
#[inline]
pub fn softplus(z: f64) -> f64 {
    if z == 0.0 {
        std::f64::consts::LN_2
    } else if z < -746.0 {
        // exp underflows to 0 (and would take libm's slow errno path to say so)
        0.0
    } else if z < -40.0 {
        // exp(z) < 2⁻⁵⁴, where log1p(x) = x − x²/2 + … rounds to x itself: skip the call
        z.exp()
    } else if z < 0.0 {
        z.exp().ln_1p()
    } else if z > 0.0 {
        z + (-z).exp().ln_1p()
    } else {
        z // NaN propagates, as in numpy
    }
}

/// The soft penetration depth `k·softplus(−(dist − dist_min)/k)`: about `dist_min − dist` when
/// overlapping, decaying like `k·exp(−gap/k)` when apart (never exactly zero).
#[inline]
pub fn penetration(dist: f64, dist_min: f64, k: f64) -> f64 {
    softplus(-(dist - dist_min) / k) * k
}

/// Which integer is which direction in a five-way discrete move action.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ActionConvention {
    /// The authors' one-hot convention (index of the hot entry): 0 no-op, 1 = +x, 2 = −x,
    /// 3 = +y, 4 = −y (seed-code §1.2).
    OneHot,
    /// `mpe2`'s integer convention: 0 no-op, 1 = −x, 2 = +x, 3 = −y, 4 = +y (peer-envs §6).
    Mpe2,
}

impl ActionConvention {
    /// The unit direction of move `action` (`0..5`); out-of-range actions are a no-op.
    #[inline]
    pub fn direction(self, action: usize) -> [f64; 2] {
        let s = match self {
            ActionConvention::OneHot => 1.0,
            ActionConvention::Mpe2 => -1.0,
        };
        match action {
            1 => [s, 0.0],
            2 => [-s, 0.0],
            3 => [0.0, s],
            4 => [0.0, -s],
            _ => [0.0, 0.0],
        }
    }

    /// The action force of move `action` with the given sensitivity (`accel`, or 5.0 where the
    /// agent has none).
    #[inline]
    pub fn force(self, action: usize, sensitivity: f64) -> [f64; 2] {
        let d = self.direction(action);
        [d[0] * sensitivity, d[1] * sensitivity]
    }
}

/// A set of particles under one set of physical constants.
#[derive(Clone, Debug)]
pub struct World {
    /// Physical constants.
    pub params: WorldParams,
    /// Agents first (in agent order), then the scenario's other entities.
    pub entities: Vec<Entity>,
    forces: Vec<[f64; 2]>,
    has_force: Vec<bool>,
}

impl World {
    /// A world holding `entities` (agents first).
    pub fn new(params: WorldParams, entities: Vec<Entity>) -> Self {
        let n = entities.len();
        Self {
            params,
            entities,
            forces: vec![[0.0; 2]; n],
            has_force: vec![false; n],
        }
    }

    /// Sets entity `i`'s action force for the next [`World::step`] (replacing any earlier one).
    /// Only movable entities receive forces; for others this does nothing.
    #[inline]
    pub fn set_action_force(&mut self, i: usize, f: [f64; 2]) {
        if self.entities[i].movable {
            self.forces[i] = f;
            self.has_force[i] = true;
        }
    }

    /// The contact force on `a` from `b` (the force on `b` is its negation), or `None` where
    /// either does not collide. `a` and `b` must differ.
    #[inline]
    pub fn contact_force(&self, a: usize, b: usize) -> Option<[f64; 2]> {
        let (ea, eb) = (&self.entities[a], &self.entities[b]);
        if !ea.collide || !eb.collide {
            return None;
        }
        Some(contact(&self.params, ea, eb))
    }

    /// Advances one time step: action forces set since the last step, then pairwise contacts,
    /// then integration (with walls) in the configured order. Clears the action forces.
    ///
    /// Worlds of three free agents (movable, colliding, no speed limit) followed by inert
    /// bodies (neither movable nor colliding) without walls, `simple_spread`'s layout, take a
    /// loop specialised to it; its results equal [`World::step_general`]'s bit for bit
    /// (`tests/physics.rs` compares the two on random worlds).
    pub fn step(&mut self) {
        if self.free_agents() == Some(3) {
            return self.step_free_agents::<3>();
        }
        self.step_general();
    }

    /// [`World::step`] through the loop that serves every layout, without the specialised one.
    pub fn step_general(&mut self) {
        // simple_spread's 6 bodies with the count known, so the pair loops unroll
        match self.entities.len() {
            6 => self.step_n(6),
            n => self.step_n(n),
        }
    }

    /// `Some(k)` when the world is `k ≥ 2` free agents (movable, colliding, no speed limit)
    /// followed only by inert bodies, and has no walls: then every agent has a force each step
    /// (at least one contact pair touches it) and nothing else moves or pushes.
    #[inline]
    fn free_agents(&self) -> Option<usize> {
        if self.params.walls != WallRule::None {
            return None;
        }
        let es = &self.entities;
        let k = es
            .iter()
            .take_while(|e| e.movable && e.collide && e.max_speed.is_none())
            .count();
        (k >= 2 && es[k..].iter().all(|e| !e.movable && !e.collide)).then_some(k)
    }

    /// `step_n` for `K` free agents and inert bodies: the same expressions in the same order,
    /// without the per-body flag tests (the layout was checked by `free_agents`).
    #[inline(always)]
    fn step_free_agents<const K: usize>(&mut self) {
        let p = self.params;
        let keep = 1.0 - p.damping;
        let agents = &mut self.entities[..K];
        let mut f: [[f64; 2]; K] = self.forces[..K].try_into().expect("K forces");
        for a in 0..K {
            for b in a + 1..K {
                let c = contact(&p, &agents[a], &agents[b]);
                f[a][0] += c[0];
                f[a][1] += c[1];
                f[b][0] += -c[0];
                f[b][1] += -c[1];
            }
        }
        for (e, f) in agents.iter_mut().zip(&f) {
            if p.integration == Integration::Mpe2 {
                advance(e, &p);
            }
            e.vel[0] *= keep;
            e.vel[1] *= keep;
            e.vel[0] += (f[0] / e.mass) * p.dt;
            e.vel[1] += (f[1] / e.mass) * p.dt;
            if p.integration == Integration::Original {
                advance(e, &p);
            }
        }
        self.forces[..K].fill([0.0; 2]);
        self.has_force[..K].fill(false);
        // inert bodies never receive a force (set_action_force and the contacts skip them);
        // one made inert after receiving one is cleared as `step_n` would
        if self.has_force[K..].contains(&true) {
            self.forces[K..].fill([0.0; 2]);
            self.has_force[K..].fill(false);
        }
    }

    #[inline(always)]
    fn step_n(&mut self, n: usize) {
        for a in 0..n {
            if !self.entities[a].collide {
                continue;
            }
            for b in a + 1..n {
                if !self.entities[b].collide {
                    continue;
                }
                let f = contact(&self.params, &self.entities[a], &self.entities[b]);
                if self.entities[a].movable {
                    let fa = &mut self.forces[a];
                    fa[0] += f[0];
                    fa[1] += f[1];
                    self.has_force[a] = true;
                }
                if self.entities[b].movable {
                    let fb = &mut self.forces[b];
                    fb[0] += -f[0];
                    fb[1] += -f[1];
                    self.has_force[b] = true;
                }
            }
        }
        let p = self.params;
        let keep = 1.0 - p.damping;
        for i in 0..n {
            let e = &mut self.entities[i];
            if !e.movable {
                continue;
            }
            if p.integration == Integration::Mpe2 {
                advance(e, &p);
            }
            e.vel[0] *= keep;
            e.vel[1] *= keep;
            if self.has_force[i] {
                let f = self.forces[i];
                e.vel[0] += (f[0] / e.mass) * p.dt;
                e.vel[1] += (f[1] / e.mass) * p.dt;
            }
            if let Some(max) = e.max_speed {
                let speed = (e.vel[0] * e.vel[0] + e.vel[1] * e.vel[1]).sqrt();
                if speed > max {
                    e.vel[0] = e.vel[0] / speed * max;
                    e.vel[1] = e.vel[1] / speed * max;
                }
            }
            if p.integration == Integration::Original {
                advance(e, &p);
            }
        }
        self.forces.fill([0.0; 2]);
        self.has_force.fill(false);
    }
}

/// Contact force on `a` from `b`, numpy's expression order: `((c·Δ)/den)·pen`.
///
/// Bodies farther apart than `dist_min + 747k` get `pen = 0` (the softplus of
/// `z < −746` is 0), so the force is `(c·Δ)/den · 0`, a zero with the sign of `c·Δ`: that is
/// returned without the square root, the divisions and the exponential. The test is on the
/// squared distance and only where `747k` survives rounding next to `dist_min`, so the
/// result is the full expression's, bit for bit and sign of zero included
/// (`tests/physics.rs` compares the two over random pairs).
#[inline]
fn contact(p: &WorldParams, a: &Entity, b: &Entity) -> [f64; 2] {
    let dx = a.pos[0] - b.pos[0];
    let dy = a.pos[1] - b.pos[1];
    let d2 = dx * dx + dy * dy;
    let (c, k) = (p.contact_force, p.contact_margin);
    let dist_min = a.size + b.size;
    let far = dist_min + 747.0 * k;
    let (cx, cy) = (c * dx, c * dy);
    if far > 0.0 && d2 > far * far && k > 1e-9 * far && cx.is_finite() && cy.is_finite() {
        return [0.0f64.copysign(cx), 0.0f64.copysign(cy)];
    }
    let dist = d2.sqrt();
    let pen = penetration(dist, dist_min, k);
    let den = match p.contact_denominator {
        ContactDenominator::Dist => dist,
        ContactDenominator::DistPlusEpsilon => dist + 1e-6,
    };
    [(cx / den) * pen, (cy / den) * pen]
}

/// Wall check against `p + v·dt`, then `p += v·dt`.
#[inline]
fn advance(e: &mut Entity, p: &WorldParams) {
    let temp = [e.pos[0] + e.vel[0] * p.dt, e.pos[1] + e.vel[1] * p.dt];
    match p.walls {
        WallRule::None => {}
        WallRule::Blocking => {
            for (axis, wall) in [(0usize, -1.0f64), (0, 1.0), (1, -1.0), (1, 1.0)] {
                if e.pos[axis] > wall {
                    if temp[axis] - e.size < wall {
                        e.vel[axis] = 0.0;
                        e.pos[axis] = wall + e.size;
                    }
                } else if e.pos[axis] < wall && temp[axis] + e.size > wall {
                    e.vel[axis] = 0.0;
                    e.pos[axis] = wall - e.size;
                }
            }
        }
        WallRule::Clamp => {
            for (axis, &t) in temp.iter().enumerate() {
                if t - e.size < -1.0 {
                    e.vel[axis] = 0.0;
                    e.pos[axis] = -1.0 + e.size;
                }
                if t + e.size > 1.0 {
                    e.vel[axis] = 0.0;
                    e.pos[axis] = 1.0 - e.size;
                }
            }
        }
    }
    e.pos[0] += e.vel[0] * p.dt;
    e.pos[1] += e.vel[1] * p.dt;
}

/// Squared Euclidean distance, the radicand of [`dist`] (so `dist(a, b) == dist_sq(a, b).sqrt()`
/// bit for bit, and `dist_sq(a, b) == dist_sq(b, a)`).
#[inline]
pub fn dist_sq(a: [f64; 2], b: [f64; 2]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    dx * dx + dy * dy
}

/// `d2.sqrt() < r`, decided from `d2` against `r²` and taking the
/// square root only within a relative 10⁻¹² of the boundary, where `r²`'s rounding could
/// decide it the wrong way. The answer is the one of `sqrt` itself (the MPE rules compare
/// distances), at a multiply instead of a square root for nearly every pair.
#[inline]
pub fn closer_than(d2: f64, r: f64) -> bool {
    let r2 = r * r;
    if !(r > 0.0 && d2 >= 0.0) {
        // r ≤ 0, a negative d2 or a NaN: r² says nothing here, the definition does
        d2.sqrt() < r
    } else if d2 < r2 * (1.0 - 1e-12) {
        true
    } else if d2 > r2 * (1.0 + 1e-12) {
        false
    } else {
        d2.sqrt() < r
    }
}

/// Euclidean distance, as `sqrt(sum(square(a − b)))`.
#[inline]
pub fn dist(a: [f64; 2], b: [f64; 2]) -> f64 {
    let dx = a[0] - b[0];
    let dy = a[1] - b[1];
    (dx * dx + dy * dy).sqrt()
}
