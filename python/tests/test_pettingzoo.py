"""PettingZoo's own conformance suite, unmodified, on every environment and preset."""

from __future__ import annotations

import pytest
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test, seed_test

import chorus
from conftest import ENV_PRESETS, env_id


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_parallel_api(name, preset):
    parallel_api_test(chorus.parallel_env(name, preset), num_cycles=1000)


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_parallel_seed(name, preset):
    parallel_seed_test(lambda: chorus.parallel_env(name, preset))


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_aec_api(name, preset):
    api_test(chorus.aec_env(name, preset), num_cycles=1000)


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_aec_seed(name, preset):
    seed_test(lambda: chorus.aec_env(name, preset))


def test_list_envs_matches_the_cli_registry(cli):
    import json

    from conftest import run_cli

    out = run_cli(cli, "env", "list", "--json")
    assert out.returncode == 0, out.stderr
    listed = {}
    for row in json.loads(out.stdout):
        listed.setdefault(row["name"], []).append(row["preset"])
    assert chorus.list_envs() == listed


@pytest.mark.parametrize("name,preset", ENV_PRESETS, ids=map(env_id, ENV_PRESETS))
def test_spaces_metadata_state_render(name, preset):
    import gymnasium
    import numpy as np

    env = chorus.parallel_env(name, preset)
    spec = chorus.spec(name, preset)
    assert env.metadata["name"] == name and env.metadata["render_modes"] == ["rgb_array"]
    assert env.possible_agents == env._core.agent_names
    assert len(env.possible_agents) == spec["n_agents"]
    assert env.agents == []
    obs, infos = env.reset(seed=3)
    assert env.agents == env.possible_agents and env.agents is not env.possible_agents
    for a, d, n in zip(env.possible_agents, spec["obs_dims"], spec["n_actions"]):
        assert env.observation_space(a) is env.observation_space(a)
        assert env.action_space(a) is env.action_space(a)
        assert env.observation_space(a).shape == (d,)
        assert env.action_space(a) == gymnasium.spaces.Discrete(n)
        assert obs[a].dtype == np.float32 and obs[a].shape == (d,)
    s = env.state()
    assert s.dtype == np.float32 and s.shape == env.state_space.shape == (spec["state_dim"],)
    assert env.state_space.contains(s)
    frame = env.render()
    assert frame.dtype == np.uint8 and frame.ndim == 3 and frame.shape[2] == 3
    assert frame.shape[0] > 0 and frame.shape[1] > 0
    assert chorus.parallel_env(name, preset, render_mode=None).render() is None
    env.close()
