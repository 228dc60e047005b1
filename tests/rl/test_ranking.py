"""Rank-and-reward maths (service/rl/ranking.py) against direct computations in the test."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl import ranking
from service.rl.hashing import Featurizer, HashedFeatures, SparseRows, flatten

FEATURIZER = Featurizer(bits=6)  # 64 weights: small enough for dense finite differences


def _rows() -> SparseRows:
    context = HashedFeatures.of(flatten([{"user": {"type": "a", "age": 2.5}}]))
    actions = [HashedFeatures.of(flatten({"item": {"kind": k, "price": p}})) for k, p in
               (("x", 1.0), ("y", 0.5), ("z", 3.0), ("w", 2.0))]  # fmt: skip
    return FEATURIZER.rows(context, actions, ["x", "y", "z", "w"])


def _direct_probabilities(z: np.ndarray, allowed: np.ndarray, floor: float) -> np.ndarray:
    e = np.where(allowed, np.exp(z - z[allowed].max()), 0.0)
    pr = e / e.sum()
    k = allowed.sum()
    return np.where(allowed, (1 - k * floor) * pr + floor, 0.0)


CASES = [
    (np.array([True, True, True, True]), 0.0),
    (np.array([True, False, True, True]), 0.0),
    (np.array([True, True, True, True]), 0.05),
    (np.array([False, True, True, False]), 0.1),
]


@pytest.mark.parametrize(("allowed", "floor"), CASES)
def test_probabilities_are_the_masked_floored_softmax_of_the_scores(
    allowed: np.ndarray, floor: float
) -> None:
    rows = _rows()
    theta = np.random.default_rng(1).normal(size=FEATURIZER.dimension)
    z = ranking.scores(theta, rows)
    np.testing.assert_allclose(z, rows.dense(FEATURIZER.dimension) @ theta)
    ranked = ranking.rank(z, np.random.default_rng(0), allowed=allowed, min_probability=floor)
    expected = _direct_probabilities(z, allowed, floor)
    np.testing.assert_allclose(ranked.probabilities, expected, rtol=1e-12)
    assert (ranked.probabilities[~allowed] == 0.0).all()
    assert ranked.probability == pytest.approx(expected[ranked.action])
    for a in np.flatnonzero(allowed):
        assert ranking.probability(z, int(a), allowed=allowed, min_probability=floor) == pytest.approx(
            expected[a]
        )


def test_excluded_actions_are_never_sampled_and_the_rest_follow_their_probabilities() -> None:
    z = np.array([0.3, 2.0, -1.0, 0.0])
    allowed = np.array([True, False, True, True])
    rng = np.random.default_rng(7)
    draws = [ranking.rank(z, rng, allowed=allowed, min_probability=0.02).action for _ in range(6000)]
    counts = np.bincount(draws, minlength=4)
    assert counts[1] == 0
    expected = _direct_probabilities(z, allowed, 0.02)[allowed] * len(draws)
    chi2 = float((((counts[allowed] - expected) ** 2) / expected).sum())
    assert chi2 < 13.8  # chi-square, 2 degrees of freedom, p = 0.001


@pytest.mark.parametrize("objective", ["probability", "log_probability"])
@pytest.mark.parametrize(("allowed", "floor"), CASES)
def test_the_theta_gradient_matches_finite_differences(
    objective: str, allowed: np.ndarray, floor: float
) -> None:
    rows = _rows()
    dense = rows.dense(FEATURIZER.dimension)
    theta = np.random.default_rng(2).normal(scale=0.5, size=FEATURIZER.dimension)
    action = int(np.flatnonzero(allowed)[-1])

    def objective_of(t: np.ndarray) -> float:
        pr = _direct_probabilities(dense @ t, allowed, floor)[action]
        return float(np.log(pr) if objective == "log_probability" else pr)

    dz = ranking.logit_gradient(ranking.scores(theta, rows), action, objective,  # type: ignore[arg-type]
                                allowed=allowed, min_probability=floor)  # fmt: skip
    indices, values = ranking.theta_gradient(rows, dz)
    analytic = np.zeros(FEATURIZER.dimension)
    np.add.at(analytic, indices, values)
    h = 1e-6
    basis = np.eye(FEATURIZER.dimension)
    numeric = np.array([(objective_of(theta + h * e) - objective_of(theta - h * e)) / (2 * h) for e in basis])
    np.testing.assert_allclose(analytic, numeric, atol=1e-7)


def test_apply_update_adds_step_times_the_gradient() -> None:
    rows = _rows()
    theta = np.random.default_rng(4).normal(size=FEATURIZER.dimension)
    z = ranking.scores(theta, rows)
    dz = ranking.logit_gradient(z, 2, "log_probability")
    expected = theta + 0.3 * (rows.dense(FEATURIZER.dimension).T @ dz)
    ranking.apply_update(theta, rows, dz, 0.3)
    np.testing.assert_allclose(theta, expected)


def test_a_reward_of_one_makes_the_rewarded_action_more_likely() -> None:
    rows = _rows()
    theta = np.zeros(FEATURIZER.dimension)
    before = ranking.probability(ranking.scores(theta, rows), 1)
    for _ in range(20):
        dz = ranking.logit_gradient(ranking.scores(theta, rows), 1, "probability")
        ranking.apply_update(theta, rows, dz, 1.0)
    assert ranking.probability(ranking.scores(theta, rows), 1) > before + 0.2


def test_rank_many_gives_each_row_what_rank_gives_it_alone() -> None:
    rng = np.random.default_rng(5)
    z = rng.normal(scale=3.0, size=(40, 6))
    allowed = rng.random((40, 6)) < 0.7
    allowed[:, 2] = True  # every row allows some action
    seeds = np.arange(40)
    draws = np.array([np.random.default_rng(s).random() for s in seeds])
    floor = 0.2 / 6
    probabilities, actions, joint = ranking.rank_many(z, draws, allowed=allowed, min_probability=floor)
    for row in range(40):
        alone = ranking.rank(
            z[row], np.random.default_rng(seeds[row]), allowed=allowed[row], min_probability=floor
        )
        assert probabilities[row].tolist() == alone.probabilities.tolist()
        assert (int(actions[row]), float(joint[row])) == (alone.action, alone.probability)


def test_served_flat_gives_each_request_what_rank_many_gives_it_alone() -> None:
    """Requests of several sizes and allowed counts laid end to end, grouped by numpy: each one's
    probabilities bit for bit those of its own `rank_many` (and a chunk of one group alike)."""
    rng = np.random.default_rng(11)
    sizes = rng.integers(1, 6, size=60)
    offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
    z = rng.normal(scale=2.0, size=int(offsets[-1]))
    allowed = rng.random(int(offsets[-1])) < 0.7
    allowed[offsets[:-1]] = True  # every request allows some action
    for offsets_now, z_now, allowed_now in (
        (offsets, z, allowed),
        (np.arange(0, 31, 5), z[:30], np.ones(30, dtype=np.bool_)),  # one group
    ):
        served = ranking.served_flat(z_now, offsets_now, allowed_now, 0.2)
        for lo, hi in zip(offsets_now[:-1].tolist(), offsets_now[1:].tolist(), strict=True):
            mask = allowed_now[lo:hi]
            alone, _, _ = ranking.rank_many(
                z_now[None, lo:hi], np.zeros(1), allowed=mask[None, :],
                min_probability=ranking.shared_floor(0.2, int(mask.sum())),
            )  # fmt: skip
            assert served[lo:hi].tolist() == alone[0].tolist()
    none = ranking.served_flat(np.zeros(0), np.zeros(1, dtype=np.int64), np.zeros(0, dtype=np.bool_), 0.2)
    assert none.shape == (0,)
