#!/usr/bin/env python3
"""Dump equivalence fixtures from the real ma-gym 0.0.14 PredatorPrey (gym 0.20 API).

Each episode starts from an EXPLICIT state: after `reset()` the predators' and preys' positions
are overwritten (`agent_pos`, `prey_pos`) and the cell grid `_full_obs` is rebuilt from them, the
way `__init_full_obs` builds it ('A<i+1>' / 'P<j+1>' / '0'). Predator actions come from a chaser
policy with random moves mixed in plus scripted openings (blocked moves into walls, into other
predators and into preys); the preys move with ma-gym's own RNG.

To let our environment replay the preys exactly, the private method that EXECUTES a prey's move
(`_PredatorPrey__update_prey_pos(prey_i, move)`) is wrapped: it receives the move that survived
the up-to-5 tries (4 = NOOP when none was accepted). The wrapper records it per prey and step;
preys that are dead (captured this step or earlier) are recorded as 4.

Per step the fixture holds: `actions`, `prey_moves`, `obs` (ma-gym's 28 floats per agent),
`rewards` (float64 team reward per agent), `done` (ma-gym's single flag), `prey_alive`,
`terminated` (= no prey alive), `truncated` (= done with a prey alive, i.e. the 100-step limit),
and `state` (positions after the step; a dead prey keeps its stale position, as in ma-gym).

Usage: python dump_magym.py OUT_DIR   (see tools/peers/README.md)
"""
from __future__ import annotations

import json
import os
import sys

import gym
import numpy as np
from importlib.metadata import version

MAGYM_VERSION = version("ma-gym")
# ma-gym action numbering
DOWN, LEFT, UP, RIGHT, NOOP = 0, 1, 2, 3, 4
DELTA = {DOWN: (1, 0), LEFT: (0, -1), UP: (-1, 0), RIGHT: (0, 1), NOOP: (0, 0)}


def make(env_id: str):
    env = gym.make(env_id).unwrapped
    env.seed(0)
    env.reset()
    return env


def install_state(env, agents: list[list[int]], preys: list[list[int]], seed: int):
    """Overwrites positions after a reset, rebuilding ma-gym's grid; returns the observations."""
    assert len(agents) == env.n_agents and len(preys) == env.n_preys
    env.seed(seed)
    env.reset()
    h, w = env._grid_shape
    env.agent_pos = {i: list(p) for i, p in enumerate(agents)}
    env.prey_pos = {j: list(p) for j, p in enumerate(preys)}
    grid = [["0" for _ in range(w)] for _ in range(h)]
    for i, (r, c) in env.agent_pos.items():
        assert 0 <= r < h and 0 <= c < w and grid[r][c] == "0"
        grid[r][c] = "A" + str(i + 1)
    for j, (r, c) in env.prey_pos.items():
        assert 0 <= r < h and 0 <= c < w and grid[r][c] == "0"
        grid[r][c] = "P" + str(j + 1)
    env._full_obs = grid
    env._step_count = 0
    env._steps_beyond_done = None
    env._agent_dones = [False] * env.n_agents
    env._prey_alive = [True] * env.n_preys
    env._total_episode_reward = [0 for _ in range(env.n_agents)]
    return env.get_agent_obs()


def hook_prey_moves(env) -> list:
    """Wraps the prey-move executor; returns the list it appends (prey_i, move) to."""
    log: list = []
    original = env._PredatorPrey__update_prey_pos

    def update_prey_pos(prey_i, move):
        log.append((prey_i, NOOP if move is None else int(move)))
        return original(prey_i, move)

    env._PredatorPrey__update_prey_pos = update_prey_pos
    return log


def chase_action(env, i: int, rng, eps: float) -> int:
    """Moves predator i one step towards the nearest live prey (random action with prob eps)."""
    if rng.random() < eps:
        return int(rng.integers(0, 5))
    r, c = env.agent_pos[i]
    live = [env.prey_pos[j] for j in range(env.n_preys) if env._prey_alive[j]]
    if not live:
        return NOOP
    pr, pc = min(live, key=lambda p: abs(p[0] - r) + abs(p[1] - c))
    dr, dc = pr - r, pc - c
    if abs(dr) + abs(dc) <= 1:
        return NOOP  # already adjacent: wait for a partner
    options = []
    if dr > 0:
        options.append(DOWN)
    if dr < 0:
        options.append(UP)
    if dc > 0:
        options.append(RIGHT)
    if dc < 0:
        options.append(LEFT)
    return int(options[int(rng.integers(0, len(options)))])


def peer_config(env) -> dict:
    """ma-gym's constructor arguments read back from the live env, under our config keys."""
    return {
        "grid_shape": list(env._grid_shape),
        "n_agents": env.n_agents,
        "n_preys": env.n_preys,
        "observation": "magym",
        "see_agents": False,
        "prey_move_probs": [float(p) for p in env._prey_move_probs],
        "penalty": float(env._penalty),
        "step_cost": float(env._step_cost),
        "prey_capture_reward": float(env._prey_capture_reward),
        "max_steps": env._max_steps,
        "agent_view_mask": list(env._agent_view_mask),
    }


def run_episode(env, env_id: str, preset: str, config: dict, agents, preys, seed: int, rng,
                script: list[list[int]], eps: float, max_len: int = 100) -> dict:
    initial_obs = install_state(env, agents, preys, seed)
    log = hook_prey_moves(env)
    steps = []
    t = 0
    while True:
        actions = script[t] if t < len(script) else [chase_action(env, i, rng, eps)
                                                   for i in range(env.n_agents)]
        del log[:]
        obs, rewards, dones, info = env.step(list(actions))
        moves = [NOOP] * env.n_preys
        for prey_i, m in log:
            moves[prey_i] = m
        alive = list(info["prey_alive"])  # ma-gym returns its own list: copy it
        done = bool(all(dones))
        assert all(d == dones[0] for d in dones)
        steps.append({
            "actions": [int(a) for a in actions],
            "prey_moves": moves,
            "obs": [[float(v) for v in o] for o in obs],
            "rewards": [float(r) for r in rewards],
            "done": done,
            "prey_alive": alive,
            "terminated": not any(alive),
            "truncated": done and any(alive),
            "state": {"agents": [list(map(int, env.agent_pos[i])) for i in range(env.n_agents)],
                      "preys": [list(map(int, env.prey_pos[j])) for j in range(env.n_preys)]},
        })
        t += 1
        if done or t >= max_len:
            break
    return {
        "peer": f"ma-gym {MAGYM_VERSION} {env_id}",
        "env": "predator_prey",
        "preset": preset,
        "config": config,
        "initial_state": {"agents": [list(p) for p in agents], "preys": [list(p) for p in preys]},
        "initial_obs": [[float(v) for v in o] for o in initial_obs],
        "steps": steps,
    }


def main() -> None:
    out_dir = sys.argv[1] if len(sys.argv) > 1 else os.path.normpath(os.path.join(
        os.path.dirname(__file__), "..", "..", "crates", "chorus-gridworld", "tests", "fixtures"))
    os.makedirs(out_dir, exist_ok=True)
    rng = np.random.default_rng(12122026)
    episodes = {}

    # ---------------------------------------------------------------- 5x5, 2 predators, 1 prey
    env_id = "ma_gym:PredatorPrey5x5-v0"
    env = make(env_id)
    cfg = peer_config(env)
    # Blocked moves first: predator 0 (0,0) tries UP and LEFT into the walls, then DOWN into
    # predator 1 at (1,0); predator 1 tries UP into predator 0. Prey in the last row/column.
    script = [[UP, UP], [LEFT, NOOP], [DOWN, UP], [RIGHT, RIGHT]]
    episodes["magym5_chase_corner"] = run_episode(
        env, env_id, "magym-5x5", cfg, [[0, 0], [1, 0]], [[4, 4]], 101, rng, script, eps=0.15)
    # Prey starts with two predators adjacent: captured on the first step with NOOPs.
    episodes["magym5_instant_capture"] = run_episode(
        env, env_id, "magym-5x5", cfg, [[2, 1], [1, 2]], [[2, 2]], 102, rng, [[NOOP, NOOP]],
        eps=0.0)
    # Prey in the corner starts with one predator adjacent (a -0.5 step at once), then the chase.
    episodes["magym5_one_adjacent"] = run_episode(
        env, env_id, "magym-5x5", cfg, [[3, 4], [4, 1]], [[4, 4]], 103, rng,
        [[NOOP, NOOP]], eps=0.2)
    # Mostly random predators: long episode, possibly to the 100-step truncation.
    episodes["magym5_random"] = run_episode(
        env, env_id, "magym-5x5", cfg, [[0, 4], [4, 0]], [[2, 2]], 104, rng, [], eps=0.9)

    # Truncation: predator 0 patrols (0,0)-(0,1) (UP into the wall now and then), predator 1
    # patrols (3,4)-(4,4). No cell touches both patrols, so the prey can never be caught; it
    # wanders (sometimes next to one predator: -0.5) until the 100-step limit.
    patrol = [[RIGHT, UP], [UP, DOWN], [LEFT, DOWN], [LEFT, UP]] * 25
    episodes["magym5_truncated"] = run_episode(
        env, env_id, "magym-5x5", cfg, [[0, 0], [3, 4]], [[2, 2]], 105, rng, patrol, eps=0.0)

    # ---------------------------------------------------------------- 7x7, 4 predators, 2 preys
    env_id = "ma_gym:PredatorPrey7x7-v0"
    env = make(env_id)
    cfg = peer_config(env)
    # Predators in a column (moves into each other are blocked), preys at the edges.
    script = [[DOWN, UP, DOWN, UP], [LEFT, LEFT, LEFT, LEFT], [RIGHT, RIGHT, RIGHT, RIGHT]]
    episodes["magym7_chase"] = run_episode(
        env, env_id, "magym-7x7", cfg, [[2, 0], [3, 0], [4, 0], [5, 0]], [[0, 6], [6, 3]], 201, rng,
        script, eps=0.1)
    # Preys next to each other (one blocks the other's moves), predators around them.
    episodes["magym7_preys_adjacent"] = run_episode(
        env, env_id, "magym-7x7", cfg, [[1, 1], [1, 5], [5, 1], [5, 5]], [[3, 3], [3, 4]],
        202, rng, [], eps=0.2)
    # Prey 0 is captured at once (two predators adjacent); prey 1 must be hunted down while the
    # dead prey's stale cell stays free.
    episodes["magym7_one_captured"] = run_episode(
        env, env_id, "magym-7x7", cfg, [[0, 1], [1, 0], [6, 0], [5, 5]], [[0, 0], [3, 6]],
        203, rng, [[NOOP, NOOP, NOOP, NOOP]], eps=0.15)

    total_steps = 0
    for name, ep in episodes.items():
        path = os.path.join(out_dir, f"{name}.json")
        with open(path, "w") as f:
            json.dump(ep, f, separators=(",", ":"))
            f.write("\n")
        steps = ep["steps"]
        total_steps += len(steps)
        captures = sum(1 for a, b in zip([[True] * len(steps[0]["prey_alive"])]
                                         + [s["prey_alive"] for s in steps],
                                         [s["prey_alive"] for s in steps])
                       for x, y in zip(a, b) if x and not y)
        halves = sum(1 for s in steps if any(abs(r - (-0.51)) < 1e-12 for r in s["rewards"][:1]))
        print(f"{path}: {len(steps)} steps, captures={captures}, -0.51 steps={halves}, "
              f"rewards={sorted(set(s['rewards'][0] for s in steps))}, "
              f"terminated={steps[-1]['terminated']}, truncated={steps[-1]['truncated']}")
    print("total steps", total_steps)


if __name__ == "__main__":
    main()
