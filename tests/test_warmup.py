"""``dbb-gym warmup``: every face's kernels compiled ahead, nothing left for a later process."""

import os
import subprocess
import sys

import pytest

from dbb_gym.warmup import FACES, warmup

# A process that steps every warmup face and prints the kernels numba compiled for it.
_COUNT = """
from numba.core import event
record = event.RecordingListener()
event.register("numba:compile", record)
from dbb_gym.warmup import FACES
for face in FACES.values():
    face()
print(sorted({e.data["dispatcher"].py_func.__qualname__ for _, e in record.buffer
              if e.is_start and "dispatcher" in e.data}))
"""


def test_warmup_refuses_what_it_does_not_know():
    with pytest.raises(ValueError, match="faces must be one of"):
        warmup(("gpu",))
    with pytest.raises(ValueError, match="jobs must be an integer >= 1"):
        warmup(("env",), jobs=0)


def test_warmup_reports_each_face_and_a_failure_names_it(monkeypatch, tmp_path):
    lines = []
    done = warmup(("pettingzoo",), jobs=1, report=lines.append)  # the suite's cache: warm
    assert [d["face"] for d in done] == ["pettingzoo"] and done[0]["seconds"] > 0
    assert lines == [f"compiled pettingzoo in {done[0]['seconds']:.1f} s"]
    broken = tmp_path / "python"  # the face's process fails
    broken.write_text("#!/bin/sh\necho 'no kernels here' >&2\nexit 3\n")
    broken.chmod(0o755)
    monkeypatch.setattr(sys, "executable", str(broken))
    with pytest.raises(RuntimeError, match="warmup of 'pettingzoo' failed:\nno kernels here"):
        warmup(("pettingzoo",), jobs=1, report=None)


@pytest.mark.slow
def test_after_warmup_a_new_process_compiles_nothing(tmp_path):
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    subprocess.run([sys.executable, "-m", "dbb_gym.cli", "warmup"], env=env, check=True,
                   capture_output=True, timeout=1200)
    out = subprocess.run([sys.executable, "-c", _COUNT], env=env, check=True,
                         capture_output=True, text=True, timeout=600)
    assert out.stdout.strip().splitlines()[-1] == "[]", out.stdout
    assert set(FACES) == {"env", "vector", "pettingzoo"}


def test_the_first_task_built_on_an_empty_cache_says_it_compiles_once(tmp_path):
    """One line on stderr before the first compile; nothing once the cache holds it."""
    from dbb_gym.sim.kernels import FIRST_COMPILE_NOTE

    code = ("from dbb_gym.engine.task import TaskBatch\n"
            "TaskBatch(scenario='static'); TaskBatch(scenario='static')\n")
    cold = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          env={**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}, check=True)
    assert cold.stderr.count(FIRST_COMPILE_NOTE) == 1
    assert "dbb-gym warmup" in FIRST_COMPILE_NOTE
    step = code + ("import numpy as np\nt = TaskBatch(scenario='static')\n"
                   "t.reset(np.ones(1, bool), [np.random.default_rng(0)])\n"
                   "t.step(np.zeros((1, 5)))\n")  # compiles the kernel if not yet cached
    subprocess.run([sys.executable, "-c", step], check=True, capture_output=True)
    warm = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                          check=True)
    assert FIRST_COMPILE_NOTE not in warm.stderr  # the kernel is in the cache now
