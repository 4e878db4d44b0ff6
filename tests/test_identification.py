import json

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from dbb_gym.cli import main
from dbb_gym.model.configurations import paper_configuration
from dbb_gym.model.dbb import DBBModel
from dbb_gym.model.identification import (
    INDEX_NAMES,
    MeasurementProtocol,
    candidate_pool,
    least_squares,
    maximize_index,
    measure_responses,
    measurement_vector,
    model_mse,
    observability_indices,
    regressor_matrix,
    singular_values,
)

TRUE_J = np.array([[0.81, 0.02, 0.0], [-0.19, 0.68, 0.0], [-0.09, -0.40, 0.0], [0.01, -0.02, 0.98]])


def test_regressor_and_measurements_follow_eqs_13_14(rng):
    X = rng.normal(size=(5, 3))
    A = regressor_matrix(X)
    assert A.shape == (20, 9)
    np.testing.assert_array_equal(A[0:5, 0:2], X[:, :2])
    np.testing.assert_array_equal(A[5:10, 2:4], X[:, :2])
    np.testing.assert_array_equal(A[10:15, 4:6], X[:, :2])
    np.testing.assert_array_equal(A[15:20, 6:9], X)
    assert np.count_nonzero(A) == 5 * 9
    Y = rng.normal(size=(5, 4))
    np.testing.assert_array_equal(measurement_vector(Y)[5:10], Y[:, 1])


def test_least_squares_recovers_known_J_from_noisy_data(rng):
    X = candidate_pool(200, rng)
    Y = X @ TRUE_J.T + rng.normal(scale=1e-3, size=(200, 4))
    model = least_squares(X, Y)
    np.testing.assert_allclose(model.J, TRUE_J, atol=1e-3)
    # Eq. (12) literally, with the normal equations, gives the same answer.
    A, b = regressor_matrix(X), measurement_vector(Y)
    k = np.linalg.solve(A.T @ A, A.T @ b)
    np.testing.assert_allclose(model.J[[0, 0, 1, 1, 2, 2, 3, 3, 3], [0, 1, 0, 1, 0, 1, 0, 1, 2]],
                               k, atol=1e-12)
    assert model_mse(model, X, Y) == pytest.approx(4e-6, rel=0.2)


def test_mse_worked_value():
    model = DBBModel(np.zeros((4, 3)))
    X = np.zeros((2, 3))
    Y = np.array([[1.0, 0.0, 0.0, 0.0], [1.0, 1.0, 1.0, 1.0]])
    assert model_mse(model, X, Y) == pytest.approx((1 + 4) / 2)  # eq. (36)


def test_indices_match_hand_computed_values():
    # Blocks: [Gx Gy] = diag(2, 1) -> sigma 2, 1 (three times); [Gx Gy phi] -> 3, 2, 1.
    X = np.array([[2.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 3.0]])
    sigma = np.array([3, 2, 2, 2, 2, 1, 1, 1, 1], dtype=float)
    np.testing.assert_allclose(singular_values(X), sigma)
    np.testing.assert_allclose(singular_values(X), np.linalg.svd(regressor_matrix(X),
                                                                 compute_uv=False))
    got = observability_indices(X)
    assert got["O1"] == pytest.approx(48 ** (1 / 9) / np.sqrt(3))
    assert got["O2"] == pytest.approx(1 / 3)
    assert got["O3"] == pytest.approx(1.0)
    assert got["O4"] == pytest.approx(1 / 3)
    assert got["O5"] == pytest.approx(1 / (1 / 3 + 4 / 2 + 4 / 1))
    identity = observability_indices(np.eye(3))
    assert identity == pytest.approx({"O1": 1 / np.sqrt(3), "O2": 1, "O3": 1, "O4": 1, "O5": 1 / 9})


def test_singular_values_match_svd_of_random_designs(rng):
    for _ in range(5):
        X = rng.normal(size=(int(rng.integers(3, 12)), 3))
        np.testing.assert_allclose(singular_values(X),
                                   np.linalg.svd(regressor_matrix(X), compute_uv=False), atol=1e-10)


@given(seed=st.integers(0, 2**16), size=st.integers(3, 12), index=st.sampled_from(INDEX_NAMES))
@settings(max_examples=40, deadline=None)
def test_algorithm_1_never_lowers_the_index(seed, size, index):
    rng = np.random.default_rng(seed)
    pool = candidate_pool(150, rng)
    design = maximize_index(pool, size, index, rng)
    assert np.all(np.diff(design.history) >= -1e-12)
    assert len(set(design.rows.tolist())) == size
    assert observability_indices(pool[design.rows])[index] == pytest.approx(design.value)


def test_algorithm_1_removes_the_row_that_least_lowers_the_index(rng):
    """One exchange equals the brute-force 'add best, then remove least harmful'."""
    pool = candidate_pool(25, rng)
    start = np.array([0, 1, 2, 3])
    design = maximize_index(pool, 4, "O1", initial=start, max_iterations=1)

    def o1(rows):
        return observability_indices(pool[list(rows)])["O1"]

    added = max((i for i in range(25) if i not in start), key=lambda i: o1([*start, i]))
    grown = [*start, added]
    best_removal = max(range(5), key=lambda j: o1(grown[:j] + grown[j + 1:]))
    expected = grown[:best_removal] + grown[best_removal + 1:]
    assert sorted(design.rows.tolist()) == sorted(expected)
    assert design.history[1] == pytest.approx(o1(expected))


def test_bad_identification_input_raises(rng):
    pool = candidate_pool(10, rng)
    with pytest.raises(ValueError, match="size must be an integer >= 3"):
        maximize_index(pool, 2)
    with pytest.raises(ValueError, match="index must be one of"):
        maximize_index(pool, 3, "O9")
    with pytest.raises(ValueError, match="pool needs more than size"):
        maximize_index(pool, 10)
    with pytest.raises(ValueError, match="S >= 3"):
        least_squares(pool[:2], np.zeros((2, 4)))
    with pytest.raises(ValueError, match="inputs must be finite"):
        least_squares(np.full((4, 3), np.nan), np.zeros((4, 4)))
    with pytest.raises(ValueError, match="window must be"):
        MeasurementProtocol(window=0.05)


def test_simulated_measurements_give_a_plausible_model(rng):
    """Pure G_x'' stretches d_x at about G_x''; phi'' turns the box at about phi''."""
    sheet, grasp = paper_configuration(1)
    X = np.array([[0.4, 0, 0], [0, 0.4, 0], [0, 0, 0.3], [-0.4, 0, 0], [0, -0.4, 0], [0, 0, -0.3]])
    Y = measure_responses(sheet, grasp, X)
    model = least_squares(X, Y)
    assert 0.6 < model.J[0, 0] < 1.0
    assert 0.5 < model.J[1, 1] < 1.0
    assert model.J[2, 1] < 0  # pulling the long side apart lifts the sag
    assert 0.9 < model.J[3, 2] < 1.05
    # Responses are measured in parallel environments: a batch of one gives the same.
    np.testing.assert_allclose(measure_responses(sheet, grasp, X[:1]), Y[:1], atol=1e-12)


def test_identify_command_writes_the_documented_json(tmp_path, capsys):
    path = tmp_path / "id.json"
    main(["identify", "--configuration", "2", "--samples", "5", "--pool", "200",
          "--validation", "16", "--json", str(path)])
    record = json.loads(path.read_text())
    assert np.asarray(record["J"]).shape == (4, 3)
    assert set(record["indices"]) == {"O1", "O2", "O3", "O4", "O5"}
    assert record["samples"] == 5 and record["configuration"] == 2
    assert isinstance(record["mse"], float) and record["mse"] >= 0
    assert "MSE (eq. 36" in capsys.readouterr().out
