"""The engine as a service uses it: reproducibility, chunking, the empty log, bad input,
cancellation and progress, a log that changes between passes, and the warnings."""

from __future__ import annotations

import math
from collections.abc import Iterator

import numpy as np
import pytest

from service.evaluation.engine import (
    EMPTY_LOG_WARNING,
    Candidate,
    EvaluationCancelled,
    EvaluationInputError,
    EvaluationLogChanged,
    EvaluationResult,
    EvaluationSettings,
    LogChunk,
    PolicyShape,
    evaluate,
)
from service.evaluation.estimators import BootstrapSums, bootstrap_block
from tests.evaluation.synthetic import chunks_of, world

WORLD = world((3,), seed=5)
THETA_LOG = np.random.default_rng(6).normal(0, 0.5, WORLD.policy.theta_shape)
THETA = np.random.default_rng(7).normal(0, 1.0, WORLD.policy.theta_shape)
LOG = WORLD.log(np.random.default_rng(8), 700, THETA_LOG, 0.02)
CANDIDATES = [
    Candidate("theta", theta=THETA),
    Candidate("theta", "greedy", THETA),
    Candidate("uniform"),
    Candidate("logging"),
]


def test_the_same_seed_gives_the_same_result_and_another_seed_other_intervals() -> None:
    a = evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 100), seed=3).to_json()
    b = evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 100), seed=3).to_json()
    c = evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 100), seed=4).to_json()
    assert a == b
    for x, y in zip(a["candidates"], c["candidates"], strict=True):
        assert (
            x["estimates"]["ips"]["estimate"] == y["estimates"]["ips"]["estimate"]
        )  # the point does not resample
        assert x["estimates"]["ips"]["low"] != y["estimates"]["ips"]["low"]


@pytest.fixture(scope="module")
def in_one_chunk() -> EvaluationResult:
    """The estimates every chunk size below is compared with, computed once (read only)."""
    return evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 700), seed=3)


@pytest.mark.parametrize("size", [1, 13, 256, 700])
def test_the_chunk_size_does_not_change_the_estimates(size: int, in_one_chunk: EvaluationResult) -> None:
    reference = in_one_chunk
    got = evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, size), seed=3)
    for r, g in zip(reference.candidates, got.candidates, strict=True):
        for name in ("ips", "snips", "dr"):
            for field in ("estimate", "low", "high"):  # equal up to float summation order
                assert getattr(g.estimates[name], field) == pytest.approx(
                    getattr(r.estimates[name], field), rel=1e-11
                )
        assert g.effective_sample_size == pytest.approx(r.effective_sample_size, rel=1e-12)


def test_bootstrap_units_are_single_decisions_up_to_32768() -> None:
    assert [bootstrap_block(n) for n in (0, 1, 32768, 32769, 65537, 10**6)] == [1, 1, 1, 2, 3, 31]


@pytest.mark.parametrize("block", [2, 5])
def test_bootstrap_units_of_several_decisions_do_not_depend_on_the_chunks_either(block: int) -> None:
    values = np.random.default_rng(0).normal(size=(103, 3))
    whole = BootstrapSums(16, 3, block)
    whole.add(9, 0, values)
    parts = BootstrapSums(16, 3, block)
    for lo, hi in [(0, 1), (1, 8), (8, 9), (9, 60), (60, 103)]:
        parts.add(9, lo, values[lo:hi])
    np.testing.assert_allclose(parts.sums, whole.sums, rtol=1e-12)
    np.testing.assert_array_equal(parts.counts, whole.counts)
    assert whole.counts.mean() == pytest.approx(103, rel=0.3)  # sum_t c_tb: about n per replicate


@pytest.mark.parametrize(
    "factory",
    [
        lambda: iter(()),
        lambda: iter([LogChunk(np.zeros((0, 2)), np.zeros((0, 1), np.int64), np.zeros(0), np.zeros(0), [])]),
    ],
)
def test_an_empty_log_gives_no_estimate_and_says_why(factory: object) -> None:
    result = evaluate(WORLD.shape, CANDIDATES, factory)  # type: ignore[arg-type]
    assert result.decisions == 0 and math.isnan(result.observed_mean)
    body = result.to_json()
    assert body["observed_mean"] is None and body["decisions"] == 0
    for candidate in body["candidates"]:
        assert candidate["estimates"] == {"ips": None, "snips": None, "dr": None}
        assert candidate["warnings"] == [EMPTY_LOG_WARNING]
        assert candidate["effective_sample_size"] is None


@pytest.mark.parametrize(
    ("candidate", "message"),
    [
        (Candidate("theta", theta=np.zeros((2, 3))), "shape"),
        (Candidate("current", theta=np.zeros((3, 4))), "shape"),
        (Candidate("policy"), "needs a theta"),
        (Candidate("theta", theta=np.full((3, 3), np.nan)), "finite"),
        (Candidate("uniform", theta=np.zeros((3, 3))), "takes no theta"),
        (Candidate("theta", theta=np.zeros((3, 3)), min_probability=0.5), "min_probability"),
        (Candidate("theta", theta=np.zeros((3, 3)), min_probability=-0.1), "min_probability"),
        (Candidate("logging", "greedy"), "logging"),
        (Candidate("logging", min_probability=0.1), "logging"),
        (Candidate("theta", "argmax", np.zeros((3, 3))), "mode"),  # type: ignore[arg-type]
    ],
)
def test_a_candidate_that_cannot_be_scored_is_an_input_error(candidate: Candidate, message: str) -> None:
    calls = []

    def chunks() -> Iterator[LogChunk]:
        calls.append(1)
        yield LOG

    with pytest.raises(EvaluationInputError, match=message):
        evaluate(WORLD.shape, [Candidate("uniform"), candidate], chunks)
    assert calls == []  # refused before reading the log


def test_a_candidate_whose_logits_overflow_is_an_input_error() -> None:
    with pytest.raises(EvaluationInputError, match="not finite"):
        evaluate(WORLD.shape, [Candidate("theta", theta=np.full((3, 3), 1e308))], chunks_of(LOG, 100))


def bad(**changes: object) -> LogChunk:
    fields = {"states": LOG.states[:5], "actions": LOG.actions[:5], "probability": LOG.probability[:5],
              "rewards": LOG.rewards[:5], "allowed": [None] * 5}  # fmt: skip
    fields.update(changes)
    return LogChunk(**fields)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("chunk", "message"),
    [
        (bad(probability=np.array([0.5, 0.0, 0.5, 0.5, 0.5])), r"\(0, 1\]"),
        (bad(probability=np.array([0.5, 1.5, 0.5, 0.5, 0.5])), r"\(0, 1\]"),
        (bad(actions=np.array([[0], [1], [3], [0], [0]])), "out of range"),
        (bad(states=np.zeros((5, 3))), "2 numbers"),
        (bad(rewards=np.array([0.0, np.nan, 0.0, 0.0, 0.0])), "finite"),
        (bad(allowed=[None] * 4), "masks"),
        (bad(allowed=[None, [[0], [1]], None, None, None]), "heads"),
        (bad(allowed=[None, [[5]], None, None, None]), "outside"),
        (bad(allowed=[None, [[]], None, None, None]), "allows no action"),
        (
            bad(actions=np.array([[0], [1], [2], [0], [0]]), allowed=[None, [[0, 2]], None, None, None]),
            "forbids",
        ),
    ],
)
def test_a_log_that_does_not_fit_the_policy_is_an_input_error(chunk: LogChunk, message: str) -> None:
    with pytest.raises(EvaluationInputError, match=message):
        evaluate(WORLD.shape, [Candidate("uniform")], lambda: iter([chunk]))


def test_a_shape_that_does_not_add_up_is_an_input_error() -> None:
    with pytest.raises(EvaluationInputError, match="columns"):
        evaluate(PolicyShape("identity", True, 2, 5, (3,)), [Candidate("uniform")], chunks_of(LOG, 100))
    with pytest.raises(EvaluationInputError, match="feature map"):
        evaluate(PolicyShape("pixels", False, 2, 2, (3,)), [Candidate("uniform")], chunks_of(LOG, 100))


@pytest.mark.parametrize("stop_after", [0, 3, 7, 9])
def test_should_stop_cancels_between_chunks(stop_after: int) -> None:
    read = []

    def chunks() -> Iterator[LogChunk]:
        for chunk in chunks_of(LOG, 100)():  # 7 chunks per pass
            read.append(1)
            yield chunk

    checks = []

    def should_stop() -> bool:
        checks.append(1)
        return len(checks) > stop_after

    with pytest.raises(EvaluationCancelled):
        evaluate(WORLD.shape, CANDIDATES, chunks, should_stop=should_stop)
    # a check before every chunk is pulled, and one that finds the pass's end (the 8th)
    assert len(read) == (stop_after if stop_after <= 7 else stop_after - 1)


def test_progress_counts_both_passes_and_learns_the_total() -> None:
    seen: list[tuple[int, int]] = []
    evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 300), progress=lambda d, t: seen.append((d, t)))
    assert seen == [(300, 0), (600, 0), (700, 0), (1000, 1400), (1300, 1400), (1400, 1400)]
    seen.clear()
    evaluate(
        WORLD.shape, CANDIDATES, chunks_of(LOG, 300), progress=lambda d, t: seen.append((d, t)), total=700
    )
    assert seen[0] == (300, 1400) and seen[-1] == (1400, 1400)


def test_a_log_that_changes_between_the_passes_is_refused() -> None:
    passes = []

    def growing() -> Iterator[LogChunk]:
        passes.append(1)
        yield from chunks_of(LOG, 100)()
        if len(passes) == 2:
            yield LOG

    with pytest.raises(EvaluationLogChanged, match="more than"):
        evaluate(WORLD.shape, CANDIDATES, growing)

    def shrinking() -> Iterator[LogChunk]:
        passes.append(1)
        yield from list(chunks_of(LOG, 100)())[: 7 if len(passes) % 2 else 6]

    passes.clear()
    with pytest.raises(EvaluationLogChanged, match="600"):
        evaluate(WORLD.shape, CANDIDATES, shrinking)


def test_unsupported_decisions_are_counted_and_warned_about() -> None:
    probability = LOG.probability.copy()
    probability[:70] = 1e-7  # 10% of the decisions: the log gave the chosen action almost nothing
    log = LogChunk(LOG.states, LOG.actions, probability, LOG.rewards, LOG.allowed)
    result = evaluate(
        WORLD.shape,
        [Candidate("uniform"), Candidate("theta", "greedy", THETA), Candidate("logging")],
        chunks_of(log, 100),
    )
    uniform, greedy, logging = result.candidates
    assert uniform.unsupported_share == pytest.approx(0.1)
    assert any("unsupported" in w for w in uniform.warnings)
    # greedy puts mass only on its argmax: an unsupported decision counts only where that is the logged action
    phi = WORLD.phi(LOG.states[:70])
    argmax = np.argmax(phi @ THETA, axis=1)
    assert greedy.unsupported_share == pytest.approx(np.sum(argmax == LOG.actions[:70, 0]) / 700)
    assert logging.unsupported_share == 0.0 and logging.warnings == []  # its weights are 1 by definition


@pytest.mark.parametrize(
    ("small_ess", "small_share", "warned"), [(150.0, 0.0, True), (0.0, 0.2, True), (0.0, 0.1, False)]
)
def test_a_small_effective_sample_size_is_warned_about(
    small_ess: float, small_share: float, warned: bool
) -> None:
    far = Candidate("theta", "greedy", -50 * THETA_LOG)  # the logging policy's least likely actions
    settings = EvaluationSettings(small_ess=small_ess, small_ess_share=small_share)
    result = evaluate(WORLD.shape, [far, Candidate("logging")], chunks_of(LOG, 700), settings=settings)
    assert 100 < result.candidates[0].effective_sample_size < 0.2 * 700
    assert any("effective sample size" in w for w in result.candidates[0].warnings) == warned
    assert result.candidates[1].warnings == []


def test_a_candidate_with_no_mass_on_any_logged_action_has_no_snips() -> None:
    log = LogChunk(LOG.states, np.zeros((700, 1), np.int64), LOG.probability, LOG.rewards, [[[0, 1]]] * 700)
    theta = np.zeros((3, 3))
    theta[2, 1] = 5.0  # greedy: action 1 everywhere, never the logged 0
    got = evaluate(WORLD.shape, [Candidate("theta", "greedy", theta)], chunks_of(log, 300)).candidates[0]
    assert got.estimates["ips"].estimate == 0.0 and math.isnan(got.estimates["snips"].estimate)
    assert got.to_json()["estimates"]["snips"] is None
    assert any("no mass" in w for w in got.warnings)


@pytest.mark.parametrize(
    "changes",
    [{"replicates": 0}, {"confidence": 1.0}, {"folds": 1}, {"ridge": 0.0}, {"max_joint_actions": 0}],
)
def test_settings_out_of_range_are_input_errors(changes: dict[str, float]) -> None:
    with pytest.raises(EvaluationInputError, match=next(iter(changes))):
        EvaluationSettings(**changes)  # type: ignore[arg-type]


def test_the_stored_form_names_the_method() -> None:
    body = evaluate(WORLD.shape, CANDIDATES, chunks_of(LOG, 700), seed=3).to_json()
    assert body["method"] == {
        "bootstrap": "poisson", "replicates": 200, "confidence": 0.95, "seed": 3, "bootstrap_unit": 1,
        "reward_model": "joint", "folds": 5, "ridge": 1.0,
    }  # fmt: skip
    assert [c["kind"] for c in body["candidates"]] == ["theta", "theta", "uniform", "logging"]
    assert set(body["candidates"][0]["estimates"]) == {"ips", "snips", "dr"}
