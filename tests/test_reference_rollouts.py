"""Every face replays its recorded reference rollout (tests/reference_rollouts.py).

History of the reference file, so that a difference is never explained away:

1. Recorded on the commit before the engine restructure (issue 11, ``4cd5930``); the
   restructured engine replayed it bit-identically except the shielded ``"grippers"``-mode
   runs (closed-form eq. (9) map instead of six probing evaluations: at most 4.4e-15
   relative over the 40 steps).
2. Re-recorded with the per-environment physics layout (issue 12): the sheet's state is
   ``(B, n, 3)`` and its spring dot products are summed x + y + z in both backends (an
   einsum's order depends on its SIMD path), which moved the last bits (at most 1.7e-14
   relative over the unshielded and most shielded rollouts; the shielded PettingZoo
   rollout crossed a degenerate QP active set and moved by 1e-3). The compiled and numpy
   physics give the same bits (``tests/test_sheet.py``), so the reference holds for both.
3. Re-recorded when the filter's default QP backend became the exact active-set solver
   (``FilterConfig.backend="auto"``): the shielded rollouts moved by OSQP's tolerance.
4. Re-recorded when the per-step measurements were compiled (``dbb_gym/model/kernels.py``:
   box tracking, grasp rates, eq. (9) with the formation keeping, clearances, the
   observation's obstacle slots; a few sums in another order): every observation
   replayed bit for bit, rewards and ``info`` floats moved by at most 3e-12 relative; the
   reported ``info["cbf"]["correction"]`` is now one batched norm (last bits).

Every rollout must replay it bit for bit.
"""

import numpy as np
import pytest

from tests.reference_rollouts import PATH, record_all


@pytest.fixture(scope="module")
def replayed() -> dict[str, np.ndarray]:
    return record_all()


def test_rollouts_match_the_reference(replayed: dict[str, np.ndarray]) -> None:
    reference = np.load(PATH)
    missing = sorted(set(reference.files) - set(replayed))
    assert not missing, f"keys no longer produced: {missing[:10]}"
    differ = [key for key in reference.files
              if reference[key].shape != replayed[key].shape
              or not np.array_equal(replayed[key], reference[key], equal_nan=True)]
    assert not differ, f"{len(differ)} arrays not bit-identical, e.g. {differ[:10]}"
