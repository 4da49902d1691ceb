#!/usr/bin/env python3
"""Dump equivalence fixtures from the real `mpe2` package (PettingZoo's MPE, v1.1.1).

Every episode starts from an EXPLICIT state: the scenario is reset with a seed (which fixes
nothing we rely on), then the positions, velocities and goals are overwritten on the live
`world` object, so the Rust environment can start from exactly the same state through
`Env::reset_to_json`. The episode is then stepped through the Parallel API with discrete
integer actions and everything the peer returns is recorded:

* `initial_obs` / `steps[t].obs`: the float32 observations mpe2 returns, written as the exact
  decimal of the float32 value (Python floats round-trip exactly through JSON);
* `steps[t].rewards`: the float64 rewards (Python floats);
* `steps[t].terminated` / `steps[t].truncated`: any agent's flag (mpe2 sets all agents alike);
* `steps[t].state`: the float64 world state after the step in our state JSON format, for
  diagnosing a mismatch (the Rust tests do not need it to pass).

Usage: python dump_mpe2.py OUT_DIR   (see tools/peers/README.md)
"""
from __future__ import annotations

import json
import os
import sys

import numpy as np

import mpe2
from mpe2 import simple_reference_v3, simple_speaker_listener_v4, simple_spread_v3

MPE2_VERSION = getattr(mpe2, "__version__", None)
if MPE2_VERSION is None:
    from importlib.metadata import version

    MPE2_VERSION = version("mpe2")


def f64(x) -> list[float]:
    return [float(v) for v in np.asarray(x, dtype=np.float64)]


def world_state(world, extra: dict) -> dict:
    state = {
        "agents": [{"pos": f64(a.state.p_pos), "vel": f64(a.state.p_vel)} for a in world.agents],
        "landmarks": [{"pos": f64(lm.state.p_pos)} for lm in world.landmarks],
    }
    state.update(extra)
    return state


def set_state(world, agents: list[dict], landmarks: list[list[float]]) -> None:
    assert len(agents) == len(world.agents) and len(landmarks) == len(world.landmarks)
    for a, s in zip(world.agents, agents):
        a.state.p_pos = np.array(s["pos"], dtype=np.float64)
        a.state.p_vel = np.array(s.get("vel", [0.0, 0.0]), dtype=np.float64)
        a.state.c = np.zeros(world.dim_c)
    for lm, p in zip(world.landmarks, landmarks):
        lm.state.p_pos = np.array(p, dtype=np.float64)
        lm.state.p_vel = np.zeros(world.dim_p)


def run_episode(penv, peer: str, env_name: str, config: dict, agents, landmarks, actions,
                extra_state, set_goals=None, seed: int = 0) -> dict:
    """Resets `penv`, installs the explicit state, replays `actions` (list of per-agent lists)."""
    penv.reset(seed=seed)
    raw = penv.unwrapped
    world = raw.world
    set_state(world, agents, landmarks)
    if set_goals is not None:
        set_goals(world)
    names = list(raw.possible_agents)
    step_extra = {k: v for k, v in extra_state.items() if k != "step"}
    initial_state = world_state(world, dict(extra_state, step=0))
    initial_obs = [[float(v) for v in raw.observe(n)] for n in names]
    steps = []
    for t, acts in enumerate(actions):
        assert penv.agents, f"episode over before step {t}"
        obs, rew, term, trunc, _ = penv.step({n: int(a) for n, a in zip(names, acts)})
        steps.append({
            "actions": [int(a) for a in acts],
            "obs": [[float(v) for v in obs[n]] for n in names],
            "rewards": [float(rew[n]) for n in names],
            "terminated": bool(any(term[n] for n in names)),
            "truncated": bool(any(trunc[n] for n in names)),
            "state": world_state(world, dict(step_extra, step=t + 1)),
        })
        if steps[-1]["terminated"] or steps[-1]["truncated"]:
            assert t == len(actions) - 1, "actions left after the end of the episode"
    return {
        "peer": f"mpe2 {MPE2_VERSION} {peer}",
        "env": env_name,
        "config": config,
        "initial_state": initial_state,
        "initial_obs": initial_obs,
        "steps": steps,
    }


def random_state(rng, n_agents: int, n_landmarks: int, vel_scale: float = 0.0):
    agents = [{"pos": f64(rng.uniform(-1, 1, 2)), "vel": f64(rng.uniform(-vel_scale, vel_scale, 2))}
              for _ in range(n_agents)]
    landmarks = [f64(rng.uniform(-1, 1, 2)) for _ in range(n_landmarks)]
    return agents, landmarks


# ---------------------------------------------------------------------------- simple_spread

def spread_episodes(rng):
    penv = simple_spread_v3.parallel_env(N=3, local_ratio=0.5, max_cycles=25, continuous_actions=False)
    config = {"n_agents": 3, "local_ratio": 0.5, "max_cycles": 25}
    peer = "simple_spread_v3"
    out = {}

    # 1. Random state (with initial velocities), uniformly random actions, run to truncation.
    agents, landmarks = random_state(rng, 3, 3, vel_scale=0.5)
    actions = rng.integers(0, 5, size=(25, 3)).tolist()
    out["simple_spread_random"] = run_episode(penv, peer, "simple_spread", config, agents, landmarks,
                                              actions, {})

    # 2. Agents start overlapping (pairwise distances 0.08..0.2 < 0.3): contact forces push them
    #    apart while the actions push them back together; collisions counted for many steps.
    agents = [{"pos": [0.0, 0.0], "vel": [0.0, 0.0]},
              {"pos": [0.1, 0.05], "vel": [-0.2, 0.0]},
              {"pos": [-0.05, 0.15], "vel": [0.1, -0.3]}]
    landmarks = [[0.5, 0.5], [-0.5, -0.25], [0.0, 0.9]]
    actions = ([[2, 1, 3]] * 6 + [[0, 0, 0]] * 4 + [[4, 3, 3]] * 5 + [[1, 2, 0]] * 5
               + rng.integers(0, 5, size=(5, 3)).tolist())
    out["simple_spread_overlap"] = run_episode(penv, peer, "simple_spread", config, agents, landmarks,
                                               actions, {})

    # 3. Head-on: agents 0 and 1 drive at each other along x, agent 2 crosses their path along y;
    #    contacts start mid-episode. Agents 0 and 2 start exactly at distance 0.3 = size sum,
    #    which is NOT a collision (strict <) but already feels the softplus force (ln 2 * k * 100).
    agents = [{"pos": [-0.6, 0.0], "vel": [0.0, 0.0]},
              {"pos": [0.6, 0.0], "vel": [0.0, 0.0]},
              {"pos": [-0.3, 0.0], "vel": [0.0, 0.0]}]
    landmarks = [[0.0, 0.0], [0.8, -0.8], [-0.8, 0.8]]
    actions = ([[2, 1, 4]] * 8 + [[2, 1, 3]] * 4 + [[0, 0, 0]] * 3 + [[1, 2, 4]] * 5 + [[3, 4, 2]] * 5)
    out["simple_spread_headon"] = run_episode(penv, peer, "simple_spread", config, agents, landmarks,
                                              actions, {})

    # 4. Pressing: the three agents start slightly overlapping (0.28, 0.287, 0.287 < 0.3) and
    #    push into each other, so contact forces and the actions balance for many steps and the
    #    per-agent collision counts differ between agents and over time.
    agents = [{"pos": [0.0, 0.0], "vel": [0.0, 0.0]},
              {"pos": [0.28, 0.0], "vel": [0.0, 0.0]},
              {"pos": [0.14, 0.25], "vel": [0.0, 0.0]}]
    landmarks = [[0.14, 0.1], [1.0, 1.0], [-1.0, -0.5]]
    actions = ([[2, 1, 3]] * 10 + [[2, 1, 4]] * 5 + [[2, 2, 3]] * 5 + [[0, 1, 1]] * 5)
    out["simple_spread_press"] = run_episode(penv, peer, "simple_spread", config, agents, landmarks,
                                             actions, {})

    # 5. N=4 with local_ratio 0.3: with the default 0.5 the global and local weights are
    #    interchangeable, so only an asymmetric ratio shows which weight goes where. Four agents
    #    start in a tight diamond (contacts at once) and random actions follow.
    penv4 = simple_spread_v3.parallel_env(N=4, local_ratio=0.3, max_cycles=25, continuous_actions=False)
    config4 = {"n_agents": 4, "local_ratio": 0.3, "max_cycles": 25}
    agents = [{"pos": [0.0, 0.2], "vel": [0.0, -0.1]}, {"pos": [0.2, 0.0], "vel": [-0.1, 0.0]},
              {"pos": [0.0, -0.2], "vel": [0.0, 0.0]}, {"pos": [-0.45, 0.0], "vel": [0.3, 0.0]}]
    landmarks = [[0.5, 0.5], [-0.5, 0.5], [0.5, -0.5], [-0.5, -0.5]]
    actions = [[3, 1, 4, 2]] * 3 + rng.integers(0, 5, size=(22, 4)).tolist()
    out["simple_spread_n4_ratio03"] = run_episode(penv4, peer, "simple_spread", config4, agents,
                                                  landmarks, actions, {})
    return out


# ---------------------------------------------------------------------------- simple_reference

def reference_episodes(rng):
    penv = simple_reference_v3.parallel_env(local_ratio=0.5, max_cycles=25, continuous_actions=False)
    config = {"local_ratio": 0.5, "max_cycles": 25}
    peer = "simple_reference_v3"
    out = {}

    def goals_setter(g):
        def set_goals(world):
            world.agents[0].goal_a = world.agents[1]
            world.agents[1].goal_a = world.agents[0]
            world.agents[0].goal_b = world.landmarks[g[0]]
            world.agents[1].goal_b = world.landmarks[g[1]]
        return set_goals

    # Action a: movement a % 5, word a // 5 (one-hot comm of dim 10).
    agents, landmarks = random_state(rng, 2, 3, vel_scale=0.3)
    actions = rng.integers(0, 50, size=(25, 2)).tolist()
    g = [2, 0]
    out["simple_reference_random"] = run_episode(
        penv, peer, "simple_reference", config, agents, landmarks, actions,
        {"goal_landmarks": g}, goals_setter(g))

    # Scripted: a block of fixed words and moves per agent (words 8, 8, then 3, 9, then 0),
    # both agents want the other at landmark 1, then random actions.
    agents = [{"pos": [-0.5, -0.5], "vel": [0.0, 0.0]}, {"pos": [0.5, 0.6], "vel": [0.1, -0.1]}]
    landmarks = [[0.7, -0.7], [-0.2, 0.3], [0.0, 0.0]]
    g = [1, 1]
    actions = ([[2 + 5 * 8, 1 + 5 * 8]] * 5 + [[4 + 5 * 3, 3 + 5 * 9]] * 5 + [[0, 0]] * 3
               + rng.integers(0, 50, size=(12, 2)).tolist())
    out["simple_reference_scripted"] = run_episode(
        penv, peer, "simple_reference", config, agents, landmarks, actions,
        {"goal_landmarks": g}, goals_setter(g))

    # local_ratio 0.2 (asymmetric, so the two reward weights cannot be swapped unnoticed).
    penv2 = simple_reference_v3.parallel_env(local_ratio=0.2, max_cycles=25, continuous_actions=False)
    agents, landmarks = random_state(rng, 2, 3, vel_scale=0.3)
    actions = rng.integers(0, 50, size=(25, 2)).tolist()
    g = [0, 2]
    out["simple_reference_ratio02"] = run_episode(
        penv2, peer, "simple_reference", {"local_ratio": 0.2, "max_cycles": 25}, agents, landmarks,
        actions, {"goal_landmarks": g}, goals_setter(g))
    return out


# ---------------------------------------------------------------------------- speaker-listener

def speaker_listener_episodes(rng):
    penv = simple_speaker_listener_v4.parallel_env(max_cycles=25, continuous_actions=False)
    config = {"max_cycles": 25}
    peer = "simple_speaker_listener_v4"
    out = {}

    def goal_setter(k):
        def set_goal(world):
            world.agents[0].goal_a = world.agents[1]
            world.agents[0].goal_b = world.landmarks[k]
            world.agents[1].goal_a = None
            world.agents[1].goal_b = None
        return set_goal

    # agents[0] = speaker (immovable, 3 words), agents[1] = listener (5 moves, silent).
    agents, landmarks = random_state(rng, 2, 3, vel_scale=0.0)
    agents[1]["vel"] = [0.2, -0.1]
    actions = np.stack([rng.integers(0, 3, 25), rng.integers(0, 5, 25)], axis=1).tolist()
    out["simple_speaker_listener_random"] = run_episode(
        penv, peer, "simple_speaker_listener", config, agents, landmarks, actions,
        {"goal_landmark": 1}, goal_setter(1))

    agents = [{"pos": [0.3, 0.3], "vel": [0.0, 0.0]}, {"pos": [-0.4, 0.2], "vel": [0.0, 0.0]}]
    landmarks = [[0.9, 0.1], [-0.6, -0.6], [0.1, 0.8]]
    actions = [[2, 2]] * 8 + [[2, 4]] * 4 + [[0, 0]] * 4 + [[1, 3]] * 5 + [[2, 1]] * 4
    out["simple_speaker_listener_scripted"] = run_episode(
        penv, peer, "simple_speaker_listener", config, agents, landmarks, actions,
        {"goal_landmark": 2}, goal_setter(2))
    return out


def main() -> None:
    out_dir = sys.argv[1] if len(sys.argv) > 1 else os.path.normpath(os.path.join(
        os.path.dirname(__file__), "..", "..", "crates", "chorus-mpe", "tests", "fixtures"))
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(20261212)
    episodes = {}
    episodes.update(spread_episodes(rng))
    episodes.update(reference_episodes(rng))
    episodes.update(speaker_listener_episodes(rng))
    for name, ep in episodes.items():
        path = os.path.join(out_dir, f"mpe2_{name}.json")
        with open(path, "w") as f:
            json.dump(ep, f, separators=(",", ":"))
            f.write("\n")
        n = len(ep["steps"])
        print(f"{path}: {n} steps, truncated={ep['steps'][-1]['truncated']}")


if __name__ == "__main__":
    main()
