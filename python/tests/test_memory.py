"""A million random steps leak no memory (resident set size stable)."""

from __future__ import annotations

import sys

import numpy as np
import pytest

import chorus


def rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * 4096


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm")
def test_a_million_random_steps_keep_rss_stable():
    env = chorus.parallel_env("predator_prey")  # oracle infos: the most objects per step
    rng = np.random.default_rng(0)
    table = [dict(zip(env.possible_agents, map(int, row))) for row in rng.integers(0, 5, (4096, 4))]
    env.reset(seed=0)
    steps = 0

    def run(n):
        nonlocal steps
        for k in range(n):
            env.step(table[(steps + k) & 4095])
            if not env.agents:
                env.reset()
        steps += n

    run(100_000)
    after_warmup = rss_bytes()
    run(900_000)
    after = rss_bytes()
    assert steps == 1_000_000
    growth = after - after_warmup
    print(f"RSS after 100k steps {after_warmup / 2**20:.1f} MiB, after 1M {after / 2**20:.1f} MiB")
    assert growth < 4 * 2**20, f"RSS grew by {growth / 2**20:.1f} MiB over 900k steps"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc/self/statm")
def test_vecenv_steps_and_views_keep_rss_stable():
    v = chorus.VecEnv("simple_spread", 64, threads=2)
    v.reset(seed=0)
    acts = [np.random.default_rng(i).integers(0, 5, (64, 3)) for i in range(16)]
    for k in range(5_000):
        v.step(acts[k & 15])
        _ = v.final_obs, v.episode_return
    before = rss_bytes()
    for k in range(50_000):
        v.step(acts[k & 15])
        _ = v.final_obs, v.episode_return
    growth = rss_bytes() - before
    assert growth < 4 * 2**20, f"RSS grew by {growth / 2**20:.1f} MiB over 50k batch steps"
