//! Hand-computed checks of the physics core: one step in each integration order, contact force
//! values, wall rules and the two action conventions.

use chorus_mpe::world::{closer_than, penetration, softplus};
use chorus_mpe::{
    ActionConvention, ContactDenominator, Entity, Integration, WallRule, World, WorldParams,
};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

/// One agent far from everything else, so no contact matters.
fn lone(params: WorldParams, size: f64, mass: f64, pos: [f64; 2], vel: [f64; 2]) -> World {
    let mut a = Entity::agent(size, mass);
    a.pos = pos;
    a.vel = vel;
    World::new(params, vec![a])
}

#[test]
fn original_order_damps_pushes_then_moves_with_new_velocity() {
    // Placement agent: mass 0.4, accel 4, damping 0.8. v = 0.5·0.2 + 4/0.4·0.1 = 1.1, p = 0.11.
    let mut w = lone(
        WorldParams::thesis(WallRule::None),
        0.045,
        0.4,
        [0.0, 0.0],
        [0.5, -0.25],
    );
    w.set_action_force(0, ActionConvention::OneHot.force(1, 4.0));
    w.step();
    let e = &w.entities[0];
    assert!(close(e.vel[0], 1.1, 1e-12), "{:?}", e.vel);
    assert!(close(e.vel[1], -0.05, 1e-12), "{:?}", e.vel);
    assert!(close(e.pos[0], 0.11, 1e-12), "{:?}", e.pos);
    assert!(close(e.pos[1], -0.005, 1e-12), "{:?}", e.pos);
    // Held push: v ← 0.2 v + 1 converges to 1.25 (seed-code §1.3).
    for _ in 0..60 {
        w.set_action_force(0, ActionConvention::OneHot.force(1, 4.0));
        w.step();
    }
    assert!(close(w.entities[0].vel[0], 1.25, 1e-9));
}

#[test]
fn mpe2_order_moves_with_old_velocity_first() {
    // mpe2: mass 1, damping 0.25, sensitivity 5. p = 0 + 0.5·0.1 = 0.05; v = 0.5·0.75 + 0.5.
    let mut w = lone(WorldParams::mpe2(), 0.15, 1.0, [0.0, 1.0], [0.5, 0.0]);
    w.set_action_force(0, ActionConvention::Mpe2.force(2, 5.0));
    w.step();
    let e = &w.entities[0];
    assert!(
        close(e.pos[0], 0.05, 1e-15) && e.pos[1] == 1.0,
        "{:?}",
        e.pos
    );
    assert!(
        close(e.vel[0], 0.875, 1e-15) && e.vel[1] == 0.0,
        "{:?}",
        e.vel
    );
    // From rest, the first step never moves (peer-envs §6).
    let mut w = lone(WorldParams::mpe2(), 0.15, 1.0, [0.3, -0.2], [0.0, 0.0]);
    w.set_action_force(0, ActionConvention::Mpe2.force(4, 5.0));
    w.step();
    assert_eq!(w.entities[0].pos, [0.3, -0.2]);
    assert_eq!(w.entities[0].vel, [0.0, 0.5]);
}

#[test]
fn max_speed_clamps_after_the_force() {
    let mut p = WorldParams::mpe2();
    p.damping = 0.0;
    let mut w = lone(p, 0.1, 1.0, [0.0, 0.0], [0.0, 0.0]);
    w.entities[0].max_speed = Some(0.3);
    w.set_action_force(0, [3.0, 4.0]); // v = (0.3, 0.4), speed 0.5 → scaled to 0.3
    w.step();
    assert!(close(w.entities[0].vel[0], 0.18, 1e-15));
    assert!(close(w.entities[0].vel[1], 0.24, 1e-15));
}

#[test]
fn softplus_follows_numpy_branches() {
    assert_eq!(softplus(0.0), std::f64::consts::LN_2);
    assert_eq!(softplus(-1000.0), 0.0);
    assert!(close(softplus(10.0), 10.0 + (-10.0f64).exp().ln_1p(), 0.0));
    assert!(close(softplus(-2.0), 0.126_928_011_042_972_1, 1e-15));
    // far apart, the call-skipping branches give numpy's `log1p(exp(z))` to the bit
    let mut z = -800.0f64;
    while z < 0.0 {
        assert_eq!(softplus(z).to_bits(), z.exp().ln_1p().to_bits(), "z = {z}");
        z += 0.0137;
    }
    // Apart by 0.05 with k = 1e-3: tiny but not zero.
    let far = penetration(0.35, 0.3, 1e-3);
    assert!(far > 0.0 && far < 1e-23, "{far}");
}

#[test]
fn contact_force_for_a_chosen_overlap() {
    // mpe2: radii 0.15, distance 0.29 → z = 10, pen = 1e-3·(10 + log1p(e^-10)), F = 100·pen.
    let mut a = Entity::agent(0.15, 1.0);
    let mut b = Entity::agent(0.15, 1.0);
    a.pos = [0.29, 0.0];
    b.pos = [0.0, 0.0];
    let w = World::new(WorldParams::mpe2(), vec![a.clone(), b.clone()]);
    let f = w.contact_force(0, 1).unwrap();
    assert!(close(f[0], 1.000_004_539_889_921_8, 1e-13), "{f:?}");
    assert_eq!(f[1], 0.0);
    // Authors' copy: radii 0.045, distance 0.08, k = 5e-3, Δ/(dist + 1e-6).
    a.size = 0.045;
    b.size = 0.045;
    a.pos = [0.0, 0.08];
    let w = World::new(WorldParams::thesis(WallRule::None), vec![a, b]);
    let f = w.contact_force(0, 1).unwrap();
    assert!(close(f[1], 1.063_450_712_387_581, 1e-12), "{f:?}");
    assert_eq!(f[0], 0.0);
    assert_eq!(
        w.params.contact_denominator,
        ContactDenominator::DistPlusEpsilon
    );
}

#[test]
fn coincident_colliders_nan_in_mpe2_finite_in_authors_copy() {
    let a = Entity::agent(0.05, 1.0);
    let w = World::new(WorldParams::mpe2(), vec![a.clone(), a.clone()]);
    assert!(w.contact_force(0, 1).unwrap()[0].is_nan());
    let w = World::new(WorldParams::thesis(WallRule::None), vec![a.clone(), a]);
    assert_eq!(w.contact_force(0, 1).unwrap(), [0.0, 0.0]);
}

#[test]
fn contacts_are_pairwise_equal_and_opposite_and_skip_non_colliders() {
    let mut es = Vec::new();
    for x in [0.0, 0.25, 0.5] {
        let mut e = Entity::agent(0.15, 1.0);
        e.pos = [x, 0.0];
        es.push(e);
    }
    let mut lm = Entity::landmark(0.5);
    lm.pos = [0.25, 0.0];
    es.push(lm);
    let mut w = World::new(WorldParams::mpe2(), es);
    let f01 = w.contact_force(0, 1).unwrap();
    let f02 = w.contact_force(0, 2).unwrap();
    let f12 = w.contact_force(1, 2).unwrap();
    assert!(w.contact_force(0, 3).is_none());
    w.step();
    // v = (F/m)·dt, in ascending order of the other entity.
    assert_eq!(w.entities[0].vel[0], ((f01[0] + f02[0]) / 1.0) * 0.1);
    assert_eq!(w.entities[1].vel[0], ((-f01[0] + f12[0]) / 1.0) * 0.1);
    assert_eq!(w.entities[2].vel[0], ((-f02[0] + -f12[0]) / 1.0) * 0.1);
    assert_eq!(w.entities[1].vel[0], 0.0); // symmetric neighbours cancel
    assert_eq!(w.entities[3].vel, [0.0, 0.0]);
    assert_eq!(w.entities[3].pos, [0.25, 0.0]);
}

#[test]
fn blocking_walls_stop_at_wall_minus_size() {
    // v = 1.25 after the push; temp = 0.9 + 0.125 + 0.045 > 1 → v = 0, x = 1 − 0.045.
    let mut w = lone(
        WorldParams::thesis(WallRule::Blocking),
        0.045,
        0.4,
        [0.9, -0.9],
        [1.25, -1.25],
    );
    w.set_action_force(0, ActionConvention::OneHot.force(1, 4.0));
    w.step();
    assert_eq!(w.entities[0].pos[0], 1.0 - 0.045);
    assert_eq!(w.entities[0].vel[0], 0.0);
    // y: v = −0.25, temp = −0.925 − 0.045 = −0.97 > −1: moves freely.
    assert!(close(w.entities[0].pos[1], -0.925, 1e-12));
    assert!(close(w.entities[0].vel[1], -0.25, 1e-12));
}

#[test]
fn blocking_walls_act_from_the_side_the_entity_is_on() {
    // Outside the arena at x = 1.2 moving inwards: the x = +1 wall holds it outside at 1 + size.
    let mut w = lone(
        WorldParams::thesis(WallRule::Blocking),
        0.045,
        0.4,
        [1.2, 0.0],
        [-10.0, 0.0],
    );
    w.step();
    assert_eq!(w.entities[0].pos[0], 1.0 + 0.045);
    // The clamp rule instead puts it back inside at 1 − size.
    let mut w = lone(
        WorldParams::thesis(WallRule::Clamp),
        0.045,
        0.4,
        [1.2, 0.0],
        [-10.0, 0.0],
    );
    w.step();
    assert_eq!(w.entities[0].pos[0], 1.0 - 0.045);
}

#[test]
fn clamp_walls_box_pushing() {
    // Agent radius 0.04 at (-0.95, 0.95) pushed to −x with v = −1.5625: temp crosses → −0.96.
    let mut w = lone(
        WorldParams::thesis(WallRule::Clamp),
        0.04,
        0.4,
        [-0.95, 0.95],
        [-1.5625, 0.0],
    );
    w.set_action_force(0, ActionConvention::OneHot.force(2, 5.0));
    w.step();
    assert_eq!(w.entities[0].pos, [-1.0 + 0.04, 0.95]);
    assert_eq!(w.entities[0].vel, [0.0, 0.0]);
}

#[test]
fn action_conventions_are_mirror_images() {
    assert_eq!(ActionConvention::OneHot.force(1, 4.0), [4.0, 0.0]);
    assert_eq!(ActionConvention::OneHot.force(2, 4.0), [-4.0, 0.0]);
    assert_eq!(ActionConvention::OneHot.force(3, 5.0), [0.0, 5.0]);
    assert_eq!(ActionConvention::OneHot.force(4, 5.0), [0.0, -5.0]);
    assert_eq!(ActionConvention::Mpe2.force(1, 5.0), [-5.0, 0.0]);
    assert_eq!(ActionConvention::Mpe2.force(2, 5.0), [5.0, 0.0]);
    assert_eq!(ActionConvention::Mpe2.force(3, 5.0), [0.0, -5.0]);
    assert_eq!(ActionConvention::Mpe2.force(4, 5.0), [0.0, 5.0]);
    assert_eq!(ActionConvention::Mpe2.force(0, 5.0), [0.0, 0.0]);
}

#[test]
fn landmarks_never_move_and_integration_enum_is_exposed() {
    let mut lm = Entity::landmark(0.05);
    lm.pos = [0.1, 0.2];
    lm.vel = [1.0, 1.0];
    let mut w = World::new(WorldParams::mpe2(), vec![lm]);
    w.set_action_force(0, [10.0, 10.0]);
    w.step();
    assert_eq!(w.entities[0].pos, [0.1, 0.2]);
    assert_eq!(WorldParams::mpe2().integration, Integration::Mpe2);
    assert_eq!(
        WorldParams::thesis(WallRule::Clamp).integration,
        Integration::Original
    );
}

#[test]
fn closer_than_agrees_with_the_square_root_at_the_boundary() {
    // every float within 64 ulps of r² (and a wider spread), for sizes the tasks use and
    // random ones: closer_than must answer as `sqrt(d2) < r` does, including where comparing
    // d2 against the rounded r² would not
    let mut rng = chorus_rng::Rng::new(3);
    let mut radii = vec![0.3, 0.2, 0.15 + 0.05, 0.1, 0.05 + 0.05, 0.15 + 0.15];
    radii.extend((0..200).map(|_| rng.uniform(1e-3, 2.0)));
    let (mut cases, mut naive_wrong) = (0, 0);
    for &r in &radii {
        let r2 = r * r;
        let mut probe = |d2: f64| {
            assert_eq!(closer_than(d2, r), d2.sqrt() < r, "d2 {d2:e} r {r:e}");
            naive_wrong += usize::from((d2 < r2) != (d2.sqrt() < r));
            cases += 1;
        };
        let mut d2 = r2;
        for _ in 0..64 {
            d2 = f64::from_bits(d2.to_bits() - 1);
        }
        for _ in 0..129 {
            probe(d2);
            d2 = f64::from_bits(d2.to_bits() + 1);
        }
        for k in [1e-14, 1e-12, 1e-10, 1e-6, 0.1, 0.9] {
            probe(r2 * (1.0 - k));
            probe(r2 * (1.0 + k));
        }
        probe(0.0);
    }
    assert_eq!(cases, radii.len() * (129 + 12 + 1));
    // radii at or below zero, negative or NaN squared distances: as sqrt decides
    let odd = [
        (0.01, -0.3),
        (0.0, 0.0),
        (0.0, -0.0),
        (-0.0, 0.3),
        (-0.01, 0.3),
        (0.01, f64::NAN),
        (f64::NAN, 0.3),
    ];
    for (d2, r) in odd {
        assert_eq!(closer_than(d2, r), d2.sqrt() < r, "d2 {d2} r {r}");
    }
    // the probes reach cases where the rounded r² alone answers wrongly
    assert!(naive_wrong > 0);
}

#[test]
fn contact_force_skips_far_pairs_without_changing_a_bit() {
    // World::contact_force against the full expression `((c·Δ)/den)·pen` over random pairs
    // near and far (around the 747k cut-off too), both denominators, margins down to 1e-20
    // and 0, both signs of c and of zero: the same bits, so the far-pair shortcut is exact
    let mut rng = chorus_rng::Rng::new(11);
    let reference = |p: &WorldParams, a: &Entity, b: &Entity| {
        let dx = a.pos[0] - b.pos[0];
        let dy = a.pos[1] - b.pos[1];
        let dist = (dx * dx + dy * dy).sqrt();
        let pen = penetration(dist, a.size + b.size, p.contact_margin);
        let den = match p.contact_denominator {
            ContactDenominator::Dist => dist,
            ContactDenominator::DistPlusEpsilon => dist + 1e-6,
        };
        [
            ((p.contact_force * dx) / den) * pen,
            ((p.contact_force * dy) / den) * pen,
        ]
    };
    let (mut far, mut near) = (0, 0);
    for case in 0..20_000 {
        let mut p = if case % 2 == 0 {
            WorldParams::mpe2()
        } else {
            WorldParams::thesis(WallRule::None)
        };
        p.contact_margin = match case % 7 {
            0 => 1e-20,
            1 => 0.0,
            2 => rng.uniform(1e-4, 0.1),
            _ => p.contact_margin,
        };
        if case % 5 == 0 {
            p.contact_force = -p.contact_force;
        }
        let mut a = Entity::agent(rng.uniform(0.01, 0.3), 1.0);
        let mut b = Entity::agent(rng.uniform(0.01, 0.3), 1.0);
        a.pos = [rng.uniform(-1.5, 1.5), rng.uniform(-1.5, 1.5)];
        let cut = a.size + b.size + 747.0 * p.contact_margin;
        // a third of the pairs straddle the cut-off distance closely
        let r = if case % 3 == 0 {
            cut * (1.0 + rng.uniform(-1e-6, 1e-6))
        } else {
            rng.uniform(0.0, 3.0)
        };
        let th = rng.uniform(0.0, std::f64::consts::TAU);
        b.pos = [a.pos[0] + r * th.cos(), a.pos[1] + r * th.sin()];
        if case % 11 == 0 {
            b.pos[1] = a.pos[1]; // dy = +0 or -0
        }
        let w = World::new(p, vec![a.clone(), b.clone()]);
        let got = w.contact_force(0, 1).unwrap();
        let want = reference(&p, &a, &b);
        for k in 0..2 {
            assert!(
                got[k].to_bits() == want[k].to_bits() || (got[k].is_nan() && want[k].is_nan()),
                "case {case}: {got:?} vs {want:?} (a {:?} b {:?} k {})",
                a.pos,
                b.pos,
                p.contact_margin
            );
        }
        if want == [0.0, 0.0] {
            far += 1;
        } else {
            near += 1;
        }
    }
    assert!(far > 5_000 && near > 5_000, "far {far} near {near}");
}

/// Every position and velocity bit of two worlds (NaNs equal to NaNs: coincident colliders
/// under `Δ/dist` make them, and both paths must make the same ones).
fn same_bits(a: &World, b: &World) -> bool {
    let eq = |x: f64, y: f64| x.to_bits() == y.to_bits() || (x.is_nan() && y.is_nan());
    a.entities
        .iter()
        .zip(&b.entities)
        .all(|(p, q)| (0..2).all(|k| eq(p.pos[k], q.pos[k]) && eq(p.vel[k], q.vel[k])))
}

#[test]
fn free_agent_step_equals_the_general_step_bit_for_bit() {
    // World::step takes a specialised loop for three free agents followed by inert bodies
    // without walls (simple_spread's layout); World::step_general is the loop every layout
    // takes. 3000 random worlds (both integration orders, both denominators, 0-3 landmarks,
    // agents overlapping, coincident or apart, steps with and without actions, -0.0
    // velocities) stepped 30 times each must give the same bits
    let mut rng = chorus_rng::Rng::new(21);
    for case in 0..3000 {
        let mut p = if case % 2 == 0 {
            WorldParams::mpe2()
        } else {
            WorldParams::thesis(WallRule::None)
        };
        if case % 3 == 0 {
            p.damping = rng.uniform(0.0, 1.0);
        }
        let mut es = Vec::new();
        for i in 0..3 {
            let mut a = Entity::agent(rng.uniform(0.05, 0.3), rng.uniform(0.5, 2.0));
            let spread = if case % 4 == 0 { 0.2 } else { 1.0 };
            a.pos = [rng.uniform(-spread, spread), rng.uniform(-spread, spread)];
            a.vel = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
            if case % 5 == 0 {
                a.vel = [-0.0, -0.0];
            }
            if case % 97 == 0 && i == 2 {
                a.pos = es.first().map_or(a.pos, |e: &Entity| e.pos); // coincident with agent 0
            }
            es.push(a);
        }
        for _ in 0..case % 4 {
            let mut l = Entity::landmark(0.05);
            l.pos = [rng.uniform(-1.0, 1.0), rng.uniform(-1.0, 1.0)];
            es.push(l);
        }
        let mut fast = World::new(p, es);
        let mut general = fast.clone();
        for t in 0..30 {
            if (case + t) % 7 != 0 {
                for i in 0..3 {
                    let f = ActionConvention::Mpe2.force(rng.index(5), 5.0);
                    fast.set_action_force(i, f);
                    general.set_action_force(i, f);
                }
            }
            fast.step();
            general.step_general();
            assert!(same_bits(&fast, &general), "case {case} step {t}");
        }
    }
    // the comparison sees a difference of one damping constant in one step
    let mut a = World::new(WorldParams::mpe2(), vec![Entity::agent(0.15, 1.0); 3]);
    for (i, e) in a.entities.iter_mut().enumerate() {
        e.pos = [i as f64 * 0.2, 0.0];
        e.vel = [0.5, -0.25];
    }
    let mut b = a.clone();
    b.params.damping = 0.25 + 1e-12;
    a.step();
    b.step_general();
    assert!(!same_bits(&a, &b));
}
