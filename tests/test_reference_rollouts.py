"""Every face replays its recorded reference rollout bit for bit (tests/reference_rollouts.py)."""

import numpy as np
import pytest

from tests.reference_rollouts import PATH, record_all


@pytest.fixture(scope="module")
def replayed() -> dict[str, np.ndarray]:
    return record_all()


def test_rollouts_are_bit_identical_to_the_reference(replayed: dict[str, np.ndarray]) -> None:
    reference = np.load(PATH)
    missing = sorted(set(reference.files) - set(replayed))
    assert not missing, f"keys no longer produced: {missing[:10]}"
    differ = [k for k in reference.files
              if reference[k].shape != replayed[k].shape
              or not np.array_equal(reference[k], replayed[k], equal_nan=True)]
    assert not differ, f"{len(differ)} arrays differ, e.g. {differ[:10]}"
