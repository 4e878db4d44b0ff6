"""Every script of examples/ runs to its end and prints what it promises (issue 46, item 5)."""

import importlib.util
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = {  # script: (an extra it needs, a fragment of what it prints)
    "quickstart.py": (None, "0 collision steps"),
    "shielded_ppo.py": ("stable_baselines3", "0 steps touched an obstacle"),
    "pettingzoo_per_gripper.py": (None, "certified True"),
    "torchrl_rollout.py": ("torchrl", "certified on every step: True"),
    "custom_scenario.py": (None, "+ deadlock resolver"),
    "shipped_policy.py": ("stable_baselines3", "collisions 0"),
}


def test_every_example_is_listed():
    assert {p.name for p in (ROOT / "examples").glob("*.py")} == set(EXAMPLES)


@pytest.mark.parametrize("script", sorted(EXAMPLES))
def test_the_example_runs(script):
    extra, promise = EXAMPLES[script]
    if extra is not None and importlib.util.find_spec(extra) is None:
        pytest.skip(f"needs {extra}")
    done = subprocess.run([sys.executable, str(ROOT / "examples" / script)], cwd=ROOT,
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert promise in done.stdout, done.stdout


def test_the_docs_quickstart_is_the_example():
    """docs/index.md and Getting started show examples/quickstart.py's code and output."""
    example = (ROOT / "examples" / "quickstart.py").read_text()
    body = example[example.index('"""', 3) + 3:].strip()
    for page in ("index.md", "getting-started.md"):
        text = (ROOT / "docs" / page).read_text()
        assert "```python\n" + body + "\n```" in text, page
        assert "success True after" in text and "shield: status optimal, certified True" in text
