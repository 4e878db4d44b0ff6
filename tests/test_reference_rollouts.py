"""Every face replays its recorded reference rollout (tests/reference_rollouts.py).

The reference was recorded on the commit before the engine restructure. Every rollout is
bit-identical to it, except the shielded ``"grippers"``-mode ones: their eq. (9) map is
now computed in closed form (``dbb_gym.model.dbb.gripper_map``) instead of probed with six
evaluations of eq. (9), which moves its last bits (measured: 4.4e-15 relative at most over
the 40 steps); those are compared to 1e-12.
"""

import numpy as np
import pytest

from tests.reference_rollouts import PATH, record_all

CLOSED_FORM_MAP = ("single-grippers-shield", "vector-grippers-shield", "parallel-shield",
                   "shared-shield")


@pytest.fixture(scope="module")
def replayed() -> dict[str, np.ndarray]:
    return record_all()


def test_rollouts_match_the_reference(replayed: dict[str, np.ndarray]) -> None:
    reference = np.load(PATH)
    missing = sorted(set(reference.files) - set(replayed))
    assert not missing, f"keys no longer produced: {missing[:10]}"
    exact, close = [], []
    for key in reference.files:
        old, new = reference[key], replayed[key]
        assert old.shape == new.shape, key
        if key.split(":")[0] in CLOSED_FORM_MAP:
            if not np.allclose(new, old, rtol=1e-12, atol=1e-12, equal_nan=True):
                close.append(key)
        elif not np.array_equal(new, old, equal_nan=True):
            exact.append(key)
    assert not exact, f"{len(exact)} arrays not bit-identical, e.g. {exact[:10]}"
    assert not close, f"{len(close)} arrays differ beyond 1e-12, e.g. {close[:10]}"
