"""The README's Python example runs as printed."""

import re
from pathlib import Path

README = Path(__file__).resolve().parents[1] / "README.md"


def test_readme_python_example_runs():
    blocks = re.findall(r"```python\n(.*?)```", README.read_text(), flags=re.S)
    assert blocks, "README has no python example"
    namespace: dict = {}
    exec(compile(blocks[0], "README.md", "exec"), namespace)
    qdd = namespace["qdd"]
    assert abs(qdd).max() < 1e-9  # forward dynamics inverts inverse dynamics
    assert namespace["dD_dmass"].shape == (3, 3, 3)
    assert 1.0e5 < float(namespace["F_hold"][0]) < 2.0e5  # boom holding force ~140 kN


def test_readme_setup_commands_match_ci():
    text = README.read_text()
    ci = (README.parent / ".ci" / "run").read_text()
    assert "python -m pip install '.[test]' && python -m pytest -n 2" in text
    assert "python -m pip install --quiet '.[test]'" in ci and "python -m pytest -n 2" in ci
