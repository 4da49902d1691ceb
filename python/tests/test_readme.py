"""The README's Python examples run as written."""

from __future__ import annotations

import re

import pytest

from conftest import REPO


def test_readme_random_policy_example(capsys):
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Python (`chorus_marl`)"):]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, "no python example in the README's Python section"
    exec(compile(blocks[0], "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "climbing_matrix" in out


def test_readme_torch_example_learns(capsys):
    """The README's PyTorch loop runs as written and its mean episode return improves."""
    pytest.importorskip("torch")
    text = (REPO / "README.md").read_text()
    start = text.index("`chorus.VecEnv` in a minimal PyTorch loop")
    block = re.findall(r"```python\n(.*?)```", text[start:], flags=re.S)[0]
    assert "import torch" in block
    exec(compile(block, "README.md", "exec"), {})
    lines = [ln.split() for ln in capsys.readouterr().out.strip().splitlines()]
    returns = [float(r) for _, r in lines]
    assert len(returns) == 50
    first, last = sum(returns[:5]) / 5, sum(returns[-5:]) / 5
    assert last > first + 2.0, (first, last)
