"""Every face replays its recorded reference (tests/reference_rollouts.py) on any CPU.

Two checks, neither bit for bit: the last bits of a numba kernel, a numpy reduction, glibc's
libm or OpenBLAS follow the CPU (FMA variants, SIMD width), and bit-identity across
machines is not a property the code can have.

- **One step from each recorded state** (``test_one_step_from_each_recorded_state``): the
  environment and its wrappers are restored from the pickled state the file holds (every
  reset and every 4th event) and the recorded event is applied once more. No closed loop
  lies between the recording and the check, so chaos cannot amplify round-off.
- **The first steps of each rollout from a fresh build**
  (``test_the_first_steps_from_a_fresh_build``): the first ``FIRST_EVENTS`` events of
  each rollout from construction (identification of J included). It needs no pickle, so
  it holds across a refactor that changes a class's layout, when the recorded states stop
  loading and the file must be recorded anew.

Tolerance ``TOLERANCE = 1e-9`` on each array's largest difference, divided by
``max(1, max |recorded|)`` (relative for large values, absolute for small ones). Measured
(``tests/reference_rollouts.py``'s :func:`difference`): the previous reference, recorded on
another CPU, replayed here within 1.8e-14 over all 40 steps of every rollout (4.4e-15 in the
first 10); here under the second code-generation target of ``.ci/run`` (numba's generic
CPU, numpy's dispatch targets and glibc's FMA/AVX2 paths off) within 8.9e-15. 1e-9 leaves
five orders of magnitude for round-off and stays far below any real change: a relative
change of 1e-6 in the springs' stiffness, the observation's length scale or the action
moves the one-step outputs by 9.7e-8 to 3e-5 (``test_a_real_change_fails_the_check``).

History of the reference file, so that a difference is never explained away:

1. Recorded on the commit before the engine restructure (issue 11, ``4cd5930``).
2. Re-recorded with the per-environment physics layout (issue 12).
3. Re-recorded when the filter's default QP backend became the exact active-set solver.
4. Re-recorded when the per-step measurements were compiled (``dbb_gym/model/kernels.py``).
5. Re-recorded in this form (issue 25: states and tolerances instead of bit-identity) from
   the unchanged code; the arrays it shares with the previous ``.npz`` agree with it
   within 1.8e-14 (scaled as above).
6. Re-recorded when the shield gained the certificate over the obstacle set (issue 26):
   ``info["cbf"]`` has two more keys (``certified``, ``backup``); every array the previous
   file held came out identical (difference 0: no backup was needed on these rollouts).
7. Re-recorded when the gatekeeper gained its bound on the sides (``Gatekeeper.dims_cap``,
   a new attribute the pickled states lacked): every output came out identical to the
   previous file's (difference 0).
8. Re-recorded when the filter maths moved to ``dbb_gym.cbf`` (issue 27: the pickled states
   name their classes' modules): every output identical to the previous file's
   (difference 0).
9. Re-recorded when the task took its shield as an attribute (issue 27:
   ``TaskBatch.shield``, attached once, replaced the wrappers' arming): before, the old
   states loaded with the shield re-attached passed every check; every output of the new
   file identical to the previous file's (difference 0).
10. Re-recorded when ``info`` gained ``costs`` (issue 29; ``TaskBatch.dims_limits``, a new
    attribute the pickled states lacked), on an Intel Xeon (the previous files: an AMD
    EPYC): over all 40 steps of every rollout, every array the previous file held came out
    within 1.8e-14 of it (scaled as above); the new keys are the ``costs`` terms only.
11. Re-recorded when each shared-parameter slot's info gained ``shield_correction`` (issue
    29): every array the previous file held came out identical (difference 0); the new
    keys are that one per slot.
12. Re-recorded when the shield's deformation limits moved onto the grasp and it gained
    its promises and tube margin (issue 47: ``TransportCore._envelope_gain`` and
    ``Shield.promises``, new attributes the pickled states lacked; ``info["cbf"]`` gained
    ``model_error``, ``tube`` and ``broken_promises``), on an AMD EPYC: the unshielded
    rollouts came out within 8.9e-15 of the previous file (scaled as above), the shielded
    ones differ from their second event on (the new rows change the filter's answer), as
    the change intends.
"""

from __future__ import annotations

import pickle
from typing import Any

import numpy as np
import pytest

from tests import reference_rollouts as ref

TOLERANCE = 1e-9
FIRST_EVENTS = 10


@pytest.fixture(scope="module")
def recorded() -> dict[str, Any]:
    return ref.load()


def _where(recorded: dict[str, Any]) -> str:
    return f"(recorded on {recorded['machine']})"


def test_the_reference_covers_every_face(recorded):
    assert set(recorded["runs"]) == set(ref.faces())
    for name, records in recorded["runs"].items():
        kinds = [r["event"]["kind"] for r in records]
        assert kinds.count("step") == ref.STEPS, name
        assert all(r["state"] is not None for r in records if r["event"]["kind"] == "reset")
        assert sum(r["state"] is not None for r in records) >= ref.STEPS // ref.STATE_EVERY


@pytest.mark.parametrize("name", sorted(ref.faces()))
def test_one_step_from_each_recorded_state(recorded, name):
    face = ref.faces()[name]
    worst = []
    for i, record in enumerate(recorded["runs"][name]):
        if record["state"] is None:
            continue
        try:
            got = ref.redo(record, face)
        except (AttributeError, ModuleNotFoundError, TypeError) as exc:
            pytest.fail(f"the recorded state of event {i} no longer loads ({exc!r}): a class "
                        "changed its layout. If test_the_first_steps_from_a_fresh_build "
                        "passes, record the file anew (python tests/reference_rollouts.py) "
                        "and add a line to this module's history.")
        err, key = ref.difference(record["out"], got)
        worst.append((err, i, key))
    err, i, key = max(worst)
    assert err <= TOLERANCE, f"{name}: event {i} differs by {err:.3g} in {key!r} {_where(recorded)}"


@pytest.mark.parametrize("name", sorted(ref.faces()))
def test_the_first_steps_from_a_fresh_build(recorded, name):
    fresh = ref.rollout(ref.faces()[name])
    records = recorded["runs"][name]
    for i, (want, got) in enumerate(zip(records[:FIRST_EVENTS], fresh, strict=False)):
        assert got["event"]["kind"] == want["event"]["kind"], (name, i)
        err, key = ref.difference(want["out"], got["out"])
        assert err <= TOLERANCE, \
            f"{name}: event {i} differs by {err:.3g} in {key!r} {_where(recorded)}"


def _perturbed_difference(record: dict[str, Any], face: ref.Face, change: Any) -> float:
    env = pickle.loads(record["state"])
    event = ref.Event(**record["event"])
    change(env, event)
    return ref.difference(record["out"], face.apply(env, event))[0]


def _stiffer(env: Any, event: ref.Event) -> None:
    env.unwrapped.task.core.sim._stiffness *= 1.0 + 1e-6


def _longer(env: Any, event: ref.Event) -> None:
    env.unwrapped.task.length *= 1.0 + 1e-6  # L: the observation's and reward's scale


def _nudged(env: Any, event: ref.Event) -> None:
    assert event.action is not None
    event.action = (event.action.astype(np.float64) * (1.0 + 1e-6)).astype(np.float32)


@pytest.mark.parametrize("change", [_stiffer, _longer, _nudged])
def test_a_real_change_fails_the_check(recorded, change):
    """A relative change of 1e-6 in the physics, the observation or the (shielded) action
    moves a step's outputs far beyond the tolerance: the check has teeth."""
    name = "single-dbb-shield"
    face = ref.faces()[name]
    steps = [r for r in recorded["runs"][name]
             if r["state"] is not None and r["event"]["kind"] == "step"]
    moved = [_perturbed_difference(r, face, change) for r in steps[:4]]
    assert min(moved) > 10 * TOLERANCE, moved
