"""chorus.VecEnv: shapes, views, auto-resets, thread-count independence."""

from __future__ import annotations

import numpy as np
import pytest

import chorus


def random_actions(v, rng):
    n = v.spec["n_actions"]
    return np.stack([rng.integers(0, k, v.n_envs) for k in n], axis=1)


def test_shapes_views_and_read_only():
    v = chorus.VecEnv("simple_speaker_listener", 5, threads=2)
    assert (v.n_envs, v.n_agents, v.obs_dim, v.threads) == (5, 2, 11, 2)
    obs = v.reset(seed=1)
    assert obs.shape == (5, 2, 11) and obs.dtype == np.float32
    # The speaker's row is zero-padded past its 3 values.
    assert np.all(obs[:, 0, 3:] == 0)
    o, r, te, tr = v.step(np.zeros((5, 2), dtype=np.int64))
    assert o.shape == (5, 2, 11) and r.shape == (5, 2) and te.shape == tr.shape == (5,)
    assert r.dtype == np.float32 and te.dtype == np.bool_ and tr.dtype == np.bool_
    assert v.final_obs.shape == (5, 2, 11)
    assert v.team_reward.shape == v.episode_return.shape == v.episode_len.shape == (5,)
    assert v.episode_len.dtype == np.uint32
    for arr in (o, r, te, tr, v.obs, v.final_obs, v.team_reward, v.episode_return, v.episode_len):
        assert not arr.flags.writeable
        with pytest.raises(ValueError):
            arr[...] = 0
    # Views of the runner's own buffers: overwritten in place by the next step.
    before = o.copy()
    v.step(np.ones((5, 2), dtype=np.int64))
    assert not np.array_equal(before, o)
    np.testing.assert_array_equal(o, v.obs)
    assert v.state().shape == (5, v.spec["state_dim"])


def test_views_keep_the_batch_alive():
    v = chorus.VecEnv("simple_spread", 3)
    obs = v.reset(seed=0)
    expected = obs.copy()
    del v
    import gc

    gc.collect()
    np.testing.assert_array_equal(obs, expected)


def test_auto_reset_and_episode_statistics():
    v = chorus.VecEnv("simple_spread", 8, threads=2)
    v.reset(seed=3)
    rng = np.random.default_rng(0)
    ret = np.zeros(8, dtype=np.float64)
    for t in range(1, 26):
        _, r, te, tr = v.step(random_actions(v, rng))
        ret += v.team_reward
        np.testing.assert_allclose(v.team_reward, r.mean(axis=1), rtol=1e-6, atol=1e-6)
        if t < 25:
            assert not te.any() and not tr.any()
    assert tr.all() and not te.any()
    assert (v.episode_len == 25).all()
    np.testing.assert_allclose(v.episode_return, ret, rtol=1e-4)
    assert not np.array_equal(v.final_obs, v.obs)  # new episodes started


@pytest.mark.parametrize("name", ["simple_spread", "predator_prey", "climbing_grid"])
def test_identical_for_any_thread_count(name):
    traces = []
    for threads in (1, 2, 3):
        v = chorus.VecEnv(name, 37, threads=threads)
        v.reset(seed=42)
        rng = np.random.default_rng(1)
        trace = []
        for _ in range(60):
            o, r, te, tr = v.step(random_actions(v, rng))
            trace.append((o.copy(), r.copy(), te.copy(), tr.copy(), v.final_obs.copy()))
        traces.append(trace)
    for other in traces[1:]:
        for a, b in zip(traces[0], other):
            for x, y in zip(a, b):
                np.testing.assert_array_equal(x, y)


def test_same_seed_same_batch_and_config():
    a = chorus.VecEnv("penalty", 4, k=-3.5)
    a.reset(seed=0)
    a.step(np.array([[0, 2]] * 4))
    np.testing.assert_array_equal(a.team_reward, np.full(4, -3.5, dtype=np.float32))
    assert a.terminated.all()


def test_action_layouts_step_alike():
    """A C-contiguous, a Fortran-ordered and a strided view of the same actions give the same
    batch; a bad entry in any layout names its copy and agent."""
    rng = np.random.default_rng(5)
    acts = [random_actions(chorus.VecEnv("simple_spread", 7), rng) for _ in range(30)]
    outs = []
    for layout in ("c", "f", "strided", "int32"):
        v = chorus.VecEnv("simple_spread", 7)
        v.reset(seed=3)
        for a in acts:
            if layout == "f":
                a = np.asfortranarray(a)
                assert not a.flags.c_contiguous
            elif layout == "strided":
                wide = np.zeros((7, 2 * v.n_agents), dtype=a.dtype)
                wide[:, ::2] = a
                a = wide[:, ::2]
                assert not a.flags.c_contiguous
            elif layout == "int32":
                a = a.astype(np.int32)
            v.step(a)
        outs.append((v.obs.copy(), v.rewards.copy(), v.episode_return.copy()))
    for o in outs[1:]:
        for x, y in zip(outs[0], o):
            np.testing.assert_array_equal(x, y)
    for layout in (np.ascontiguousarray, np.asfortranarray):
        v = chorus.VecEnv("simple_spread", 7)
        v.reset(seed=3)
        bad = np.zeros((7, 3), dtype=np.int64)
        bad[4, 2] = 5
        with pytest.raises(ValueError, match="copy 4: .*agent 2"):
            v.step(layout(bad))
