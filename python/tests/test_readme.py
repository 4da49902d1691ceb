"""The README's random-policy example runs as written."""

from __future__ import annotations

import re

from conftest import REPO


def test_readme_random_policy_example(capsys):
    text = (REPO / "README.md").read_text()
    section = text[text.index("## Python (`chorus_marl`)"):]
    blocks = re.findall(r"```python\n(.*?)```", section, flags=re.S)
    assert blocks, "no python example in the README's Python section"
    exec(compile(blocks[0], "README.md", "exec"), {})
    out = capsys.readouterr().out
    assert "climbing_matrix" in out
