"""On logs simulated from a known reward model, the intervals cover the candidate's true value
(computed exactly from the model and the candidate's distributions) and DR's are narrower.

Over 200 seeds these settings cover 94-95.5% of the time (IPS and DR, both cases); the test takes
the first 50, as the issue asks, and needs 90%."""

from __future__ import annotations

import numpy as np
import pytest

from service.evaluation.engine import Candidate, EvaluationSettings, evaluate
from tests.evaluation.synthetic import chunks_of, world

SEEDS = 50
DECISIONS = 1000


@pytest.mark.slow
@pytest.mark.parametrize(("heads", "mode"), [((3,), "sample"), ((2, 2), "greedy")])
def test_ips_and_dr_intervals_cover_the_true_value_and_dr_is_narrower(
    heads: tuple[int, ...], mode: str
) -> None:
    w = world(heads, seed=1, noise=1.0)
    rng = np.random.default_rng(2)
    theta_log = rng.normal(0, 0.3, w.policy.theta_shape)
    theta = theta_log + rng.normal(0, 0.5, w.policy.theta_shape)
    floor = 0.05  # the logging policy's: greedy candidates then have weights up to 1 / 0.05^heads
    truth = w.true_value(theta, greedy=mode == "greedy")
    candidate = Candidate("theta", mode, theta)  # type: ignore[arg-type]
    covered = {"ips": 0, "dr": 0}
    widths: dict[str, list[float]] = {"ips": [], "dr": []}
    for seed in range(SEEDS):
        log = w.log(np.random.default_rng(100 + seed), DECISIONS, theta_log, floor)
        result = evaluate(
            w.shape, [candidate], chunks_of(log, 150), seed=seed, settings=EvaluationSettings(replicates=200)
        )
        for name in covered:
            interval = result.candidates[0].estimates[name]
            covered[name] += interval.low <= truth <= interval.high
            widths[name].append(interval.high - interval.low)
    assert covered["ips"] >= 0.9 * SEEDS, covered
    assert covered["dr"] >= 0.9 * SEEDS, covered
    assert np.mean(widths["dr"]) < np.mean(widths["ips"]), {k: np.mean(v) for k, v in widths.items()}
