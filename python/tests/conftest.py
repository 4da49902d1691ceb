"""Shared fixtures: every (env, preset) of the registry and the `chorus` CLI binary."""

from __future__ import annotations

import os
import pathlib
import subprocess

import pytest

import chorus

REPO = pathlib.Path(__file__).resolve().parents[2]

ENV_PRESETS = [(name, preset) for name, presets in chorus.list_envs().items() for preset in presets]


def env_id(p):
    return f"{p[0]}/{p[1]}"


@pytest.fixture(scope="session")
def cli() -> pathlib.Path:
    """The `chorus` binary: $CHORUS_CLI, else target/debug/chorus or target/release/chorus."""
    env = os.environ.get("CHORUS_CLI")
    candidates = [pathlib.Path(env)] if env else [
        REPO / "target" / "debug" / "chorus",
        REPO / "target" / "release" / "chorus",
    ]
    for c in candidates:
        if c.is_file():
            return c
    pytest.fail(
        "the chorus CLI is needed for the equivalence and message tests: build it with "
        "`cargo build -p chorus-cli` or set CHORUS_CLI (looked at "
        + ", ".join(map(str, candidates))
        + ")"
    )


def run_cli(cli: pathlib.Path, *args: str) -> subprocess.CompletedProcess:
    """Runs `chorus ARGS...` and returns the finished process (text output)."""
    return subprocess.run([str(cli), *args], capture_output=True, text=True, timeout=120)
