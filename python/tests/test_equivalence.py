"""A Python episode equals the CLI's `chorus env rollout` of the same seed and actions.

Compared element by element: observations and rewards exactly as float32 (the CLI writes each
f32 in its shortest round-tripping decimal form, so converting it back to float32 is exact),
terminated/truncated flags, the number of steps, the start and final states (JSON), and for
Predator-Prey the oracle's sentences.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

import chorus
from conftest import ENV_PRESETS, env_id, run_cli


def rollout(cli, tmp_path, name, preset, seed, actions, state=None):
    acts = tmp_path / "actions.json"
    acts.write_text(json.dumps(actions))
    out = tmp_path / "traj.json"
    args = ["env", "rollout", name, "--preset", preset, "--seed", str(seed), "--actions", str(acts)]
    if state is not None:
        st = tmp_path / "state.json"
        st.write_text(json.dumps(state))
        args += ["--state", str(st)]
    p = run_cli(cli, *args, "--out", str(out))
    assert p.returncode == 0, p.stderr
    return json.loads(out.read_text())


def f32(rows):
    return np.asarray(rows, dtype=np.float32)


def assert_same_obs(py_obs, cli_rows, agents):
    assert sorted(py_obs) == sorted(agents)
    for a, row in zip(agents, cli_rows):
        got = py_obs[a]
        assert got.dtype == np.float32
        np.testing.assert_array_equal(got, f32(row), strict=True)


def random_actions(env, seed, steps):
    rng = np.random.default_rng(seed)
    n = [env.action_space(a).n for a in env.possible_agents]
    return [[int(rng.integers(0, k)) for k in n] for _ in range(steps)]


def compare(env, traj, seed, actions, options=None):
    agents = env.possible_agents
    obs, infos = env.reset(seed=seed, options=options)
    assert traj["initial"]["state"] == env.state_json()
    assert_same_obs(obs, traj["initial"]["obs"], agents)
    if "messages" in traj["initial"]:
        assert [infos[a]["oracle_text"] for a in agents] == traj["initial"]["messages"]
    steps = 0
    for rec, act in zip(traj["steps"], actions):
        assert rec["actions"] == act
        obs, rew, term, trunc, infos = env.step(dict(zip(agents, act)))
        steps += 1
        assert_same_obs(obs, rec["obs"], agents)
        for a, r in zip(agents, rec["rewards"]):
            assert np.float32(rew[a]) == np.float32(r), (a, rew[a], r)
        assert all(term[a] is rec["terminated"] for a in agents)
        assert all(trunc[a] is rec["truncated"] for a in agents)
        if "messages" in rec:
            assert [infos[a]["oracle_text"] for a in agents] == rec["messages"]
            vocab = env.oracle_vocab
            for a in agents:
                toks = infos[a]["oracle_tokens"]
                words = []
                for t in toks:
                    if t == 1:
                        break
                    if t != 0:
                        words.append(vocab[t])
                assert " ".join(words) == infos[a]["oracle_text"]
        if rec["terminated"] or rec["truncated"]:
            assert env.agents == []
        else:
            assert env.agents == agents
    assert steps == len(traj["steps"]) > 0
    assert env.state_json() == traj["final_state"]
    return steps


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_episode_equals_cli_rollout(cli, tmp_path, name, preset):
    env = chorus.parallel_env(name, preset)
    for seed in (0, 7):
        actions = random_actions(env, seed, env.max_steps)
        traj = rollout(cli, tmp_path, name, preset, seed, actions)
        assert traj["n_agents"] == len(env.possible_agents)
        assert traj["obs_dims"] == env.spec["obs_dims"]
        assert traj["n_actions"] == env.spec["n_actions"]
        steps = compare(env, traj, seed, actions)
        last = traj["steps"][-1]
        assert steps == env.max_steps or last["terminated"] or last["truncated"]


@pytest.mark.parametrize("name", ["predator_prey", "simple_spread", "box_pushing"])
def test_episode_from_an_explicit_state_equals_cli(cli, tmp_path, name):
    env = chorus.parallel_env(name)
    env.reset(seed=11)
    state = env.state_json()
    actions = random_actions(env, 5, env.max_steps)
    traj = rollout(cli, tmp_path, name, env.preset, 3, actions, state=state)
    compare(env, traj, 3, actions, options={"state": state})


def test_config_overrides_equal_cli(cli, tmp_path):
    env = chorus.parallel_env("simple_spread", local_ratio=0.3, n_agents=4)
    assert len(env.possible_agents) == 4
    actions = random_actions(env, 1, env.max_steps)
    acts = tmp_path / "actions.json"
    acts.write_text(json.dumps(actions))
    out = tmp_path / "traj.json"
    p = run_cli(cli, "env", "rollout", "simple_spread", "--config",
                json.dumps({"local_ratio": 0.3, "n_agents": 4}), "--seed", "2",
                "--actions", str(acts), "--out", str(out))
    assert p.returncode == 0, p.stderr
    compare(env, json.loads(out.read_text()), 2, actions)


def test_unseeded_resets_follow_the_seed_stream():
    a, b = chorus.parallel_env("predator_prey"), chorus.parallel_env("predator_prey")
    a.reset(seed=5)
    b.reset(seed=5)
    for _ in range(3):
        oa, _ = a.reset()
        ob, _ = b.reset()
        for k in oa:
            np.testing.assert_array_equal(oa[k], ob[k])
    c = chorus.parallel_env("predator_prey")
    s1 = [c.reset()[0]["agent_0"] for _ in range(4)]
    assert any(not np.array_equal(s1[0], x) for x in s1[1:])
