"""step_weights, the one weighting of an update's steps (the trainer's and the service's episodes),
against a direct computation: returns per trajectory (to go or not, its own gamma), the three
baselines over all steps, and the 1 / (T_n N) of the average."""

from __future__ import annotations

import numpy as np
import pytest

from service.rl.baseline import update_baseline
from service.rl.reinforce import step_weights


def direct(
    rewards: list[list[float]], to_go: list[bool], gammas: list[float], baseline: str
) -> list[list[float]]:
    returns = [
        [sum(g ** (k - t) * r[k] for k in range(t, len(r))) for t in range(len(r))] if tg else list(r)
        for r, tg, g in zip(rewards, to_go, gammas, strict=True)
    ]
    every = np.array([w for ws in returns for w in ws])
    if baseline == "mean":
        returns = [[w - every.mean() for w in ws] for ws in returns]
    elif baseline == "normalize":
        returns = [[(w - every.mean()) / (every.std() + 1e-8) for w in ws] for ws in returns]
    return [[w / (len(ws) * len(returns)) for w in ws] for ws in returns]


@pytest.mark.parametrize("baseline", ["none", "mean", "normalize"])
def test_step_weights_are_the_direct_computation_with_options_per_trajectory(baseline: str) -> None:
    rewards = [[1.0, -0.5, 2.0], [0.25], [3.0, 1.0, -1.0, 0.5, 2.0]]
    to_go, gammas = [True, True, False], [0.9, 0.5, 0.7]
    lengths = np.array([len(r) for r in rewards])
    padded = np.zeros((lengths.max(), len(rewards)))
    for n, r in enumerate(rewards):
        padded[: len(r), n] = r
    padded[4, 0] = 99.0  # padding beyond a trajectory's end changes nothing
    got = step_weights(
        padded, lengths, reward_to_go=np.array(to_go), gamma=np.array(gammas), baseline=baseline
    )  # type: ignore[arg-type]
    want = direct(rewards, to_go, gammas, baseline)
    for n, ws in enumerate(want):
        np.testing.assert_allclose(got[: len(ws), n], ws, rtol=1e-12, atol=1e-15)
        assert not got[len(ws) :, n].any()


def test_normalize_of_equal_returns_weighs_zero_and_an_unknown_baseline_is_refused() -> None:
    weights, valid = np.full((3, 1), 2.0), np.ones((3, 1), dtype=np.bool_)
    assert not update_baseline(weights, valid, "normalize").any()
    with pytest.raises(ValueError, match="baseline"):
        update_baseline(weights, valid, "median")  # type: ignore[arg-type]
