"""Steps per second from Python: Chorus through the PettingZoo dict API against mpe2, and the
batched runner.

    python python/bench/bench.py [--steps 200000] [--mpe2-steps 20000] [--batch-steps 2000]

Needs `chorus_marl` installed (`pip install ./python`) and, for the comparison, mpe2 1.1.1
(`pip install -r python/bench/requirements.txt`; 1.1.1 is the release with `simple_spread_v3`).
Every measurement steps uniformly random actions drawn before the clock starts; episode resets
are inside the timed loop. Each figure is the median of `--repeats` runs.
"""

from __future__ import annotations

import argparse
import os
import platform
import statistics
import time

import numpy as np

import chorus


def cpu_name() -> str:
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                if line.startswith("model name"):
                    return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def dict_api_steps_per_s(env, steps: int, seed: int) -> float:
    """Steps/s of `env.step(dict)` with actions drawn in advance (resets included)."""
    env.reset(seed=seed)
    agents = list(env.possible_agents)
    n = [env.action_space(a).n for a in agents]
    rng = np.random.default_rng(seed)
    cols = [rng.integers(0, k, steps) for k in n]
    actions = [dict(zip(agents, map(int, row))) for row in zip(*cols)]
    t = time.perf_counter()
    for a in actions:
        env.step(a)
        if not env.agents:
            env.reset()
    return steps / (time.perf_counter() - t)


def vecenv_env_steps_per_s(n_envs: int, threads: int, batch_steps: int, seed: int) -> float:
    """Environment steps/s (batch steps x n_envs) of `chorus.VecEnv("simple_spread")`."""
    v = chorus.VecEnv("simple_spread", n_envs, threads=threads)
    v.reset(seed)
    rng = np.random.default_rng(seed)
    table = [rng.integers(0, 5, (n_envs, v.n_agents)) for _ in range(64)]
    for k in range(50):  # warm-up: threads started, caches filled
        v.step(table[k & 63])
    t = time.perf_counter()
    for k in range(batch_steps):
        v.step(table[k & 63])
    return batch_steps * n_envs / (time.perf_counter() - t)


def median(f, repeats: int) -> float:
    return statistics.median(f() for _ in range(repeats))


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument("--steps", type=int, default=200_000, help="dict-API steps of chorus")
    p.add_argument("--mpe2-steps", type=int, default=20_000, help="dict-API steps of mpe2")
    p.add_argument("--batch-steps", type=int, default=2_000, help="VecEnv batch steps")
    p.add_argument("--n-envs", type=int, default=1000)
    p.add_argument("--repeats", type=int, default=3)
    a = p.parse_args()

    print(f"CPU: {cpu_name()} ({os.cpu_count()} logical cores), Python {platform.python_version()}")
    if hasattr(os, "getloadavg"):
        print("load average at start: {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))

    ours = median(
        lambda: dict_api_steps_per_s(chorus.parallel_env("simple_spread"), a.steps, 0), a.repeats
    )
    print(f"chorus.parallel_env('simple_spread')       {ours:>12,.0f} steps/s")
    try:
        from mpe2 import simple_spread_v3
    except ImportError:
        print("mpe2 simple_spread_v3 not installed: pip install -r python/bench/requirements.txt")
    else:
        theirs = median(
            lambda: dict_api_steps_per_s(simple_spread_v3.parallel_env(), a.mpe2_steps, 0),
            a.repeats,
        )
        print(f"mpe2 simple_spread_v3.parallel_env()       {theirs:>12,.0f} steps/s")
        print(f"ratio                                      {ours / theirs:>12.1f}x")
    for threads in (1, 2):
        r = median(lambda: vecenv_env_steps_per_s(a.n_envs, threads, a.batch_steps, 0), a.repeats)
        label = f"chorus.VecEnv('simple_spread', {a.n_envs}, threads={threads})"
        print(f"{label:<42} {r:>12,.0f} env steps/s")
    if hasattr(os, "getloadavg"):
        print("load average at end:   {:.2f} {:.2f} {:.2f}".format(*os.getloadavg()))


if __name__ == "__main__":
    main()
