//! Pieces every particle scenario shares: the JSON state format, its validation, and drawing.
//!
//! State format (all scenarios): `{"agents":[{"pos":[x,y],"vel":[x,y]}…],
//! "landmarks":[{"pos":[x,y]}…], "step":k}` with `vel` and `step` optional (default 0). Extra keys
//! a scenario may require or allow: `objects` (box pushing), `goal_landmarks` and `comm`
//! (simple_reference), `goal_landmark` and `comm` (speaker–listener). Keys a scenario does not
//! use are an error, so a state meant for another task is never silently half-applied.

use crate::world::{Entity, World};
use chorus_env::render::WorldView;
use chorus_env::{EnvError, Frame, Rgb};
use serde::Deserialize;
use serde_json::{json, Value};

/// A moving body in a state file.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct BodyJson {
    pub pos: [f64; 2],
    #[serde(default)]
    pub vel: [f64; 2],
}

/// The union of every scenario's state keys; each scenario checks which extras it needs.
#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
pub(crate) struct StateJson {
    pub agents: Vec<BodyJson>,
    pub landmarks: Vec<BodyJson>,
    #[serde(default)]
    pub objects: Option<Vec<BodyJson>>,
    #[serde(default)]
    pub goal_landmarks: Option<Vec<usize>>,
    #[serde(default)]
    pub goal_landmark: Option<usize>,
    #[serde(default)]
    pub comm: Option<Vec<Vec<f64>>>,
    #[serde(default)]
    pub step: usize,
}

/// Which optional keys a scenario accepts; `true` means allowed (required-ness is checked by the
/// scenario itself).
#[derive(Clone, Copy, Default)]
pub(crate) struct Extras {
    pub objects: bool,
    pub goal_landmarks: bool,
    pub goal_landmark: bool,
    pub comm: bool,
}

/// Parses and validates the common part of a state: counts, finiteness, step range, and that
/// no key foreign to the scenario is present.
pub(crate) fn parse_state(
    env: &str,
    state: &Value,
    n_agents: usize,
    n_landmarks: usize,
    max_steps: usize,
    extras: Extras,
) -> Result<StateJson, EnvError> {
    let s: StateJson = chorus_env::error::parse_state(env, state)?;
    let bad = |r: String| EnvError::bad_state(env, r);
    if s.agents.len() != n_agents {
        return Err(bad(format!(
            "expected {n_agents} agents, got {}",
            s.agents.len()
        )));
    }
    if s.landmarks.len() != n_landmarks {
        return Err(bad(format!(
            "expected {n_landmarks} landmarks, got {}",
            s.landmarks.len()
        )));
    }
    for (what, present, allowed) in [
        ("objects", s.objects.is_some(), extras.objects),
        (
            "goal_landmarks",
            s.goal_landmarks.is_some(),
            extras.goal_landmarks,
        ),
        (
            "goal_landmark",
            s.goal_landmark.is_some(),
            extras.goal_landmark,
        ),
        ("comm", s.comm.is_some(), extras.comm),
    ] {
        if present && !allowed {
            return Err(bad(format!(
                "key '{what}' is not part of this task's state"
            )));
        }
    }
    check_bodies(env, "agent", &s.agents)?;
    check_bodies(env, "landmark", &s.landmarks)?;
    if let Some(objects) = &s.objects {
        check_bodies(env, "object", objects)?;
    }
    if s.step > max_steps {
        return Err(bad(format!(
            "step {} is past the episode limit {max_steps}",
            s.step
        )));
    }
    Ok(s)
}

fn check_bodies(env: &str, what: &str, bodies: &[BodyJson]) -> Result<(), EnvError> {
    for (i, b) in bodies.iter().enumerate() {
        if !b.pos.iter().chain(&b.vel).all(|v| v.is_finite()) {
            return Err(EnvError::bad_state(
                env,
                format!("{what} {i} has a non-finite position or velocity"),
            ));
        }
    }
    Ok(())
}

/// Checks a communication block: `rows` rows of `dim` finite values.
pub(crate) fn check_comm(
    env: &str,
    comm: &[Vec<f64>],
    rows: usize,
    dim: usize,
) -> Result<(), EnvError> {
    if comm.len() != rows {
        return Err(EnvError::bad_state(
            env,
            format!("comm: expected {rows} rows, got {}", comm.len()),
        ));
    }
    for (i, c) in comm.iter().enumerate() {
        if c.len() != dim {
            return Err(EnvError::bad_state(
                env,
                format!("comm row {i}: expected {dim} values, got {}", c.len()),
            ));
        }
        if !c.iter().all(|v| v.is_finite()) {
            return Err(EnvError::bad_state(
                env,
                format!("comm row {i} has a non-finite value"),
            ));
        }
    }
    Ok(())
}

/// Copies bodies from a state into world entities `first..first+bodies.len()`.
pub(crate) fn apply_bodies(world: &mut World, first: usize, bodies: &[BodyJson], with_vel: bool) {
    for (k, b) in bodies.iter().enumerate() {
        let e = &mut world.entities[first + k];
        e.pos = b.pos;
        e.vel = if with_vel { b.vel } else { [0.0; 2] };
    }
}

/// JSON of moving bodies.
pub(crate) fn bodies_json(es: &[Entity]) -> Value {
    Value::Array(
        es.iter()
            .map(|e| json!({"pos": e.pos, "vel": e.vel}))
            .collect(),
    )
}

/// JSON of fixed bodies (position only).
pub(crate) fn positions_json(es: &[Entity]) -> Value {
    Value::Array(es.iter().map(|e| json!({"pos": e.pos})).collect())
}

/// Frame side in pixels for every particle scenario.
pub const FRAME_SIZE: u32 = 400;

/// Converts an MPE colour to a pixel colour.
pub(crate) fn rgb(c: [f64; 3]) -> Rgb {
    Rgb::from_f32(c[0] as f32, c[1] as f32, c[2] as f32)
}

/// A view that keeps every entity in the frame, at least `[-1, 1]²` (as `mpe2`'s dynamic
/// camera, which follows the farthest entity).
pub(crate) fn dynamic_view(world: &World) -> WorldView {
    let reach = world
        .entities
        .iter()
        .map(|e| e.pos[0].abs().max(e.pos[1].abs()) + e.size)
        .filter(|r| r.is_finite())
        .fold(1.0f64, f64::max);
    WorldView {
        extent: (reach * 1.05) as f32,
        size: FRAME_SIZE,
    }
}

/// The fixed `[-1, 1]²` arena view with a margin for the walls.
pub(crate) fn arena_view() -> WorldView {
    WorldView {
        extent: 1.05,
        size: FRAME_SIZE,
    }
}

/// Draws the `[-1, 1]²` walls.
pub(crate) fn draw_walls(f: &mut Frame, v: &WorldView) {
    let (x0, y0) = v.to_px(-1.0, 1.0);
    let (x1, y1) = v.to_px(1.0, -1.0);
    f.stroke_rect(
        x0.round() as i64 - 2,
        y0.round() as i64 - 2,
        (x1 - x0).round() as i64 + 4,
        (y1 - y0).round() as i64 + 4,
        2,
        Rgb::GREY,
    );
}

/// Draws one entity as a disc with a thin dark outline; `alpha` < 1 for large goal areas.
pub(crate) fn draw_entity(f: &mut Frame, v: &WorldView, e: &Entity, alpha: f32) {
    if !(e.pos[0].is_finite() && e.pos[1].is_finite()) {
        return;
    }
    let (cx, cy) = v.to_px(e.pos[0] as f32, e.pos[1] as f32);
    let r = v.len_px(e.size as f32).max(1.5);
    f.blend_circle(cx, cy, r, rgb(e.color), alpha);
    f.stroke_circle(cx, cy, r, 1.0, Rgb(40, 40, 40));
}

/// Writes `x` as `f32` into `row[k]` and returns `k + 1`.
#[inline]
pub(crate) fn put(row: &mut [f32], k: usize, x: f64) -> usize {
    row[k] = x as f32;
    k + 1
}

/// Writes the authors' 5-value block for another body `o` seen from `me` with observation range
/// `r` (placement and box pushing, seed-code §1.3/§1.4): `[1, Δx/r, Δy/r, v_x, v_y]` when
/// `dist ≤ r`, else `[0, 1, 1, 0, 0]`. Returns the next write position.
pub(crate) fn put_relative_body(
    row: &mut [f32],
    mut k: usize,
    me: &crate::world::Entity,
    o: &crate::world::Entity,
    r: f64,
) -> usize {
    if crate::world::dist(me.pos, o.pos) <= r {
        for v in [
            1.0,
            (o.pos[0] - me.pos[0]) / r,
            (o.pos[1] - me.pos[1]) / r,
            o.vel[0],
            o.vel[1],
        ] {
            k = put(row, k, v);
        }
    } else {
        row[k..k + 5].copy_from_slice(&[0.0, 1.0, 1.0, 0.0, 0.0]);
        k += 5;
    }
    k
}
