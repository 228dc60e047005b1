"""Personalizer's offline evaluation is an adapter over service/evaluation's engine: the same log
gives the same estimates through both APIs, the chunks change nothing, memory is flat in the log.

Its DR changed on 2026-12-21 (a defect of the second engine it replaces): the reward model was the
mean reward of each action id in the other folds, which ignores the context, so where rewards
depend on the context DR was little better than IPS. It is now the engine's cross-fitted ridge per
action on the context's hashed features (docs/personalizer.md); IPS, SNIPS, the daily summaries
and the bootstrap are as they were.
"""

from __future__ import annotations

import tracemalloc
from collections.abc import Iterator
from datetime import UTC, datetime, timedelta
from typing import Any

import numpy as np
import pytest

from service.evaluation.engine import Candidate, evaluate
from service.personalizer.offline import CandidateSpec, LoggedEvent, evaluate_events
from service.rl.hashing import feature_hash
from tests.evaluation.synthetic import chunks_of, world

START = datetime(2026, 3, 1, tzinfo=UTC)
END = START + timedelta(days=3)
FEATURES = ("f2", "f3")  # their hashes fall in distinct columns of the reward model (checked below)
ONLINE = CandidateSpec("Online policy", "", "Online", "logging")
RANDOM = CandidateSpec("Random", "", "Random", "uniform")
BASELINE = CandidateSpec("Baseline", "", "Baseline", "baseline")
MODEL = CandidateSpec(
    "Current model", "", "CurrentModel", "theta",
    settings={"bits": 12, "interactions": [["*", "*"]], "epsilon": 0.2},
    theta={"indices": [3, 700, 2049], "values": [0.5, -0.4, 0.9]},
)  # fmt: skip
LEARNER = CandidateSpec(
    "fast", "", "Custom", "learner",
    settings={"bits": 12, "interactions": [["*", "*"]], "epsilon": 0.2, "learning_rate": 1.0},
)  # fmt: skip


def _events_of(
    states: np.ndarray, served: np.ndarray, actions: np.ndarray, rewards: np.ndarray
) -> list[LoggedEvent]:
    """The /v1 log's decisions as rank events: the state as numeric context features, one action id
    per action, the logging policy's distribution as the ranking served."""
    out = []
    for t in range(len(rewards)):
        ids = [f"a{k}" for k in range(served.shape[1])]
        out.append(
            LoggedEvent(
                created_at=START + timedelta(minutes=5 * t),
                context=[{"s": dict(zip(FEATURES, states[t].tolist(), strict=True))}],
                actions=[{"id": i, "features": []} for i in ids],
                excluded=[],
                ranking=[{"id": i, "probability": float(p)} for i, p in zip(ids, served[t], strict=True)],
                chosen=int(actions[t]),
                probability=float(served[t, actions[t]]),
                reward=float(rewards[t]),
            )
        )
    return out


W = world((3,), seed=4, noise=0.5)
THETA_LOG = np.random.default_rng(5).normal(0, 0.5, W.policy.theta_shape)
LOG = W.log(np.random.default_rng(6), 900, THETA_LOG, 0.05)
SERVED = W.policy.distributions(THETA_LOG, W.phi(LOG.states), None, 0.05)[0]
EVENTS = _events_of(LOG.states, SERVED, LOG.actions[:, 0], LOG.rewards)


def test_the_same_log_gives_the_same_estimates_through_both_apis() -> None:
    assert len({feature_hash("s", f) & 15 for f in FEATURES}) == len(FEATURES)  # the test's premise
    v1 = evaluate(W.shape, [Candidate("uniform"), Candidate("logging")], chunks_of(LOG, 200), seed=9)
    personalizer = evaluate_events(EVENTS, [RANDOM, ONLINE], seed=9, start=START, end=END)
    uniform, logging = v1.candidates
    random, online = personalizer["policyResults"]
    for name in ("ips", "snips", "dr"):
        for field in ("estimate", "low", "high"):
            assert random["estimates"][name][field] == pytest.approx(
                getattr(uniform.estimates[name], field), rel=1e-9
            ), (name, field)
    assert random["effectiveSampleSize"] == pytest.approx(uniform.effective_sample_size, rel=1e-12)
    assert random["maxWeight"] == pytest.approx(uniform.max_weight, rel=1e-12)
    assert personalizer["observedMean"] == pytest.approx(v1.observed_mean, rel=1e-12)
    # The logging policy: w = 1, IPS = SNIPS = the observed mean through both. Its DR is not /v1's:
    # /v1 logs only the chosen action's probability (so its DR is IPS), a rank event the whole
    # ranking served, so Personalizer's DR has the control variate sum_a mu(a) q(a) - q(a_t).
    for name in ("ips", "snips"):
        assert online["estimates"][name] == pytest.approx(logging.estimates[name].to_json(), rel=1e-9)
    assert online["estimates"]["dr"]["estimate"] != logging.estimates["dr"].estimate


CHUNKED = [ONLINE, BASELINE, RANDOM, MODEL, LEARNER]


@pytest.fixture(scope="module")
def by_chunks_of_100() -> dict[str, Any]:
    """The estimates every chunk size below is compared with, computed once (read only)."""
    return evaluate_events(EVENTS, CHUNKED, seed=2, start=START, end=END, chunk=100)


@pytest.mark.parametrize("chunk", [pytest.param(1, marks=pytest.mark.slow), 7, 256, 5000])  # 1: about 2 s
def test_the_chunk_size_does_not_change_the_estimates(chunk: int, by_chunks_of_100: dict[str, Any]) -> None:
    reference = by_chunks_of_100
    got = evaluate_events(EVENTS, CHUNKED, seed=2, start=START, end=END, chunk=chunk)
    for r, g in zip(reference["policyResults"], got["policyResults"], strict=True):
        for name in ("ips", "snips", "dr"):
            assert g["estimates"][name] == pytest.approx(r["estimates"][name], rel=1e-11)
        for d_got, d_ref in zip(
            [*g["summary"], g["totalSummary"]], [*r["summary"], r["totalSummary"]], strict=True
        ):
            texts = {k for k, v in d_ref.items() if isinstance(v, str)}  # timeStamp, aggregateTimeWindow
            assert {k: d_got[k] for k in texts} == {k: d_ref[k] for k in texts}
            assert {k: v for k, v in d_got.items() if k not in texts} == pytest.approx(
                {k: v for k, v in d_ref.items() if k not in texts}, rel=1e-11
            )


def test_dr_models_the_context_which_the_per_action_mean_it_replaces_did_not() -> None:
    """Rewards depend on the context here: DR's interval is narrower than IPS's, and narrower than
    that of the old per-action-mean DR (computed below as the old engine did), and both cover."""
    spec = CandidateSpec(
        "Baseline", "", "Baseline", "baseline"
    )  # always the first action: its value is the world's
    truth = float(np.mean(W.phi(W.contexts) @ W.reward_weights[:, 0]))
    result = evaluate_events(EVENTS, [spec], seed=3, start=START, end=END)["policyResults"][0]["estimates"]
    width = {k: result[k]["high"] - result[k]["low"] for k in ("ips", "dr")}
    assert width["dr"] < 0.7 * width["ips"], width
    assert result["dr"]["low"] <= truth <= result["dr"]["high"]

    n, actions, r, mu = (
        len(EVENTS),
        LOG.actions[:, 0],
        LOG.rewards,
        SERVED[np.arange(len(EVENTS)), LOG.actions[:, 0]],
    )
    fold = np.arange(n) % 5
    q = np.array([[r[(fold != f) & (actions == a)].mean() for a in range(3)] for f in range(5)])[fold]
    w = (actions == 0) / mu
    old_terms = q[:, 0] + w * (r - q[np.arange(n), actions])  # the old DR's per-event terms
    old_se = old_terms.std() / np.sqrt(n)
    new_se = (result["dr"]["high"] - result["dr"]["low"]) / (2 * 1.96)
    assert new_se < 0.8 * old_se, (new_se, old_se)


def _stream(n: int) -> Iterator[LoggedEvent]:
    """n events, a fresh numeric context each (nothing for a cache to keep), over three days."""
    rng = np.random.default_rng(1)
    ids = ["x", "y", "z"]
    for t in range(n):
        yield LoggedEvent(
            created_at=START + timedelta(seconds=t * 259_200 / n),
            context=[{"u": {"age": float(rng.random()), "kind": "ab"[t % 2]}}],
            actions=[{"id": i, "features": [{"topic": i}]} for i in ids],
            excluded=[],
            ranking=[{"id": i, "probability": 1 / 3} for i in ids],
            chosen=t % 3,
            probability=1 / 3,
            reward=float(rng.random() < 0.5),
        )


def _peak_bytes(n: int) -> int:
    tracemalloc.start()
    try:
        evaluate_events(
            _stream(n), [ONLINE, BASELINE, RANDOM, MODEL], seed=1, start=START, end=END, chunk=500
        )
        return tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()


@pytest.mark.slow  # 20,000 events under tracemalloc: about 10 s
def test_memory_is_flat_in_the_number_of_events() -> None:
    small, large = _peak_bytes(5_000), _peak_bytes(20_000)
    assert large < 1.2 * small, (small, large)  # four times the events: the old engine peaked 2.5x higher
