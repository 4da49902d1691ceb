"""Bad input raises ValueError/KeyError with the CLI's message; nothing crashes the interpreter."""

from __future__ import annotations

import json

import numpy as np
import pytest

import chorus
from conftest import run_cli


def cli_error(cli, tmp_path, *args, actions=None):
    """The one-line error the CLI prints (without "error: "), for `env rollout ARGS`."""
    extra = []
    if actions is not None:
        f = tmp_path / "actions.json"
        f.write_text(json.dumps(actions))
        extra = ["--actions", str(f)]
    p = run_cli(cli, "env", "rollout", *args, *extra, "--out", str(tmp_path / "t.json"))
    assert p.returncode == 1
    line = p.stderr.strip()
    assert line.startswith("error: ") and "\n" not in line
    return line[len("error: "):]


@pytest.mark.parametrize(
    "args,kwargs",
    [
        (("nope",), {}),
        (("penalty", "--preset", "k-7"), {}),
        (("penalty", "--config", '{"kk": 1}'), {}),
        (("penalty", "--config", '{"k": 3}'), {}),
        (("simple_spread", "--config", '{"local_ratio": "x"}'), {}),
        (("predator_prey", "--preset", "thesis-9x9", "--config", '{"n_preys": 0}'), {}),
    ],
)
def test_unknown_names_and_bad_config_raise_the_cli_message(cli, tmp_path, args, kwargs):
    msg = cli_error(cli, tmp_path, *args)
    name = args[0]
    preset = args[args.index("--preset") + 1] if "--preset" in args else None
    config = json.loads(args[args.index("--config") + 1]) if "--config" in args else {}
    for make in (
        lambda: chorus.parallel_env(name, preset, **config),
        lambda: chorus.aec_env(name, preset, **config),
        lambda: chorus.VecEnv(name, 4, preset, threads=2, **config),
        lambda: chorus.check_config(name, preset, **config),
    ):
        with pytest.raises(ValueError) as e:
            make()
        assert str(e.value) == msg


def _actions(env, first):
    return {a: (first if i == 0 else 0) for i, a in enumerate(env.possible_agents)}


@pytest.mark.parametrize("bad", [7, 3, 99, 2**70])
def test_out_of_range_action(cli, tmp_path, bad):
    env = chorus.parallel_env("penalty")
    env.reset(seed=0)
    if bad == 2**70:
        with pytest.raises(ValueError, match="penalty: action of agent_0: invalid value"):
            env.step(_actions(env, bad))
        return
    msg = cli_error(cli, tmp_path, "penalty", actions=[[bad, 0]])
    with pytest.raises(ValueError) as e:
        env.step(_actions(env, bad))
    assert msg == f"step 1 of the actions file: {e.value}"
    # The failed step changed nothing: the episode goes on.
    assert env.agents == env.possible_agents
    env.step(_actions(env, 0))


@pytest.mark.parametrize(
    "value,phrase",
    [
        (1.5, "invalid type: floating point `1.5`, expected usize"),
        (2.0, "invalid type: floating point `2.0`, expected usize"),
        ("a", 'invalid type: string "a", expected usize'),
        (None, "invalid type: null, expected usize"),
        (True, "invalid type: boolean `true`, expected usize"),
        (-1, "invalid value: integer `-1`, expected usize"),
        ([1], "invalid type: sequence, expected usize"),
    ],
)
def test_action_of_the_wrong_type(cli, tmp_path, value, phrase):
    # The CLI reads the same value from an actions file; serde names it the same way.
    msg = cli_error(cli, tmp_path, "penalty", actions=[[value, 0]])
    assert phrase in msg
    env = chorus.parallel_env("penalty")
    env.reset(seed=0)
    with pytest.raises(ValueError) as e:
        env.step(_actions(env, value))
    assert str(e.value) == f"penalty: action of agent_0: {phrase}"


@pytest.mark.parametrize("value", [np.float32(1.0), np.bool_(True), object()])
def test_numpy_and_odd_action_types(value):
    env = chorus.parallel_env("penalty")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="penalty: action of agent_0: invalid"):
        env.step(_actions(env, value))


def test_numpy_integer_actions_are_accepted():
    env = chorus.parallel_env("penalty")
    for t in (np.int8, np.int32, np.int64, np.uint8, np.uint64):
        env.reset(seed=0)
        env.step({"agent_0": t(1), "agent_1": t(2)})


def test_missing_and_unknown_agents(cli, tmp_path):
    msg = cli_error(cli, tmp_path, "penalty", actions=[[0]])
    env = chorus.parallel_env("penalty")
    env.reset(seed=0)
    with pytest.raises(KeyError) as e:
        env.step({"agent_0": 0})
    assert msg == f"step 1 of the actions file: {e.value.args[0]}"
    with pytest.raises(KeyError, match="unknown agent 'agent_9'"):
        env.step({"agent_0": 0, "agent_1": 0, "agent_9": 0})
    with pytest.raises(KeyError, match="unknown agent"):
        env.step({"agent_0": 0, 5: 0})
    with pytest.raises(ValueError, match="actions must be a dict"):
        env.step([0, 0])


def test_step_outside_an_episode():
    env = chorus.parallel_env("penalty")
    with pytest.raises(ValueError, match="reset"):
        env.step({"agent_0": 0, "agent_1": 0})
    env.reset(seed=0)
    env.step({"agent_0": 0, "agent_1": 0})  # one-step game: the episode ends
    assert env.agents == []
    with pytest.raises(ValueError, match="episode has ended"):
        env.step({"agent_0": 0, "agent_1": 0})


def test_bad_seeds_states_and_constructor_arguments():
    env = chorus.parallel_env("predator_prey")
    for seed in (-1, 2**64, "x", 1.5):
        with pytest.raises(ValueError, match="seed must be a non-negative integer"):
            env.reset(seed=seed)
    env.reset(seed=0)
    with pytest.raises(ValueError, match="invalid state"):
        env.reset(seed=0, options={"state": {"agents": [[0, 0]]}})
    # A failed reset leaves no episode running.
    assert env.agents == []
    with pytest.raises(ValueError, match="call reset"):
        env.step({a: 0 for a in env.possible_agents})
    env.reset(seed=0)
    assert env.agents == env.possible_agents
    with pytest.raises(ValueError, match="render_mode"):
        chorus.parallel_env("penalty", render_mode="human")
    with pytest.raises(ValueError, match="cannot be converted to JSON"):
        chorus.parallel_env("penalty", k=object())
    with pytest.raises(ValueError, match="n_envs"):
        chorus.VecEnv("penalty", 0)
    with pytest.raises(ValueError, match="threads"):
        chorus.VecEnv("penalty", 2, threads=0)
    with pytest.raises(ValueError, match="n_envs must be at least 1, got -3"):
        chorus.VecEnv("penalty", -3)


def test_vecenv_bad_actions():
    v = chorus.VecEnv("penalty", 3, threads=2)
    with pytest.raises(ValueError, match="reset"):
        v.step(np.zeros((3, 2), dtype=np.int64))
    v.reset(0)
    with pytest.raises(ValueError, match=r"shape \[n_envs, n_agents\] = \[3, 2\], got shape \[2, 2\]"):
        v.step(np.zeros((2, 2), dtype=np.int64))
    with pytest.raises(ValueError, match="dtype"):
        v.step(np.zeros((3, 2), dtype=np.float32))
    bad = np.zeros((3, 2), dtype=np.int32)
    bad[2, 1] = 3
    with pytest.raises(ValueError) as e:
        v.step(bad)
    assert str(e.value) == "copy 2: penalty: action 3 of agent 1 is out of range (agent has 3 actions)"
    bad[2, 1] = -1
    with pytest.raises(ValueError, match="copy 2: penalty: action of agent 1: invalid value: integer `-1`"):
        v.step(bad)
    with pytest.raises(ValueError):
        v.step("nope")
    v.step([[0, 0], [1, 1], [2, 2]])  # lists go through numpy.asarray
    np.testing.assert_array_equal(v.team_reward, np.array([10, 2, 10], dtype=np.float32))
