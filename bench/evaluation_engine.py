"""The offline-evaluation engine alone (no database) on synthetic logs: time and peak memory.

    OPENBLAS_NUM_THREADS=1 PYTHONPATH=$PWD .venv/bin/python bench/evaluation_engine.py [--masked]

A synthetic log of a 10-action policy on 20 features (19 numbers + bias), logged by a softmax
policy with a 0.02 floor, read in chunks of 10,000 decisions (as the surface reads SQLite). Three
candidates (a theta sampled, the same theta greedy, uniform), all estimators, 2 passes. The chunks
cycle through a pool generated once, so the run measures the engine, not the generator; the
engine still sees every decision at its own row index (folds and bootstrap counts differ).

Figures: seconds, decisions per second, and the ratio to a baseline measured in the same run:
service.rl's features of every row twice (one per pass) and its masks and ``distributions`` of
the same candidates on every row once (the maths no evaluation can skip), both in CPU time (the machine
is shared: wall time is noisy). Peak memory by tracemalloc (numpy's buffers included) over the
whole call, for each log size: flat in the log's size is the point. On a shared machine run it
with OPENBLAS_NUM_THREADS=1: OpenBLAS's threads spinning for the cores other processes hold
make the small products many times slower.
"""

from __future__ import annotations

import argparse
import time
import tracemalloc
from collections.abc import Callable, Iterator
from dataclasses import dataclass

import numpy as np

from service.evaluation.engine import Candidate, EvaluationResult, LogChunk, PolicyShape, evaluate
from service.rl.features import make_feature_map
from service.rl.policy import SoftmaxLinearPolicy, mask_from_indices

STATE_SIZE = 19
ACTIONS = 10
CHUNK = 10_000
POOL = 8
"""Distinct chunks generated; the log cycles through them."""
LOGGING_FLOOR = 0.02
SHAPE = PolicyShape("identity", True, STATE_SIZE, STATE_SIZE + 1, (ACTIONS,))


@dataclass(frozen=True)
class SyntheticLog:
    chunks: list[LogChunk]
    candidates: list[Candidate]

    def factory(self, decisions: int) -> Callable[[], Iterator[LogChunk]]:
        def chunks() -> Iterator[LogChunk]:
            for i, lo in enumerate(range(0, decisions, CHUNK)):
                c = self.chunks[i % len(self.chunks)]
                n = min(CHUNK, decisions - lo)
                yield LogChunk(c.states[:n], c.actions[:n], c.probability[:n], c.rewards[:n], c.allowed[:n])

        return chunks


def synthetic_log(seed: int = 0, masked: bool = False) -> SyntheticLog:
    rng = np.random.default_rng(seed)
    policy = SoftmaxLinearPolicy((ACTIONS,), STATE_SIZE + 1)
    phi_of = make_feature_map("identity", bias=True)
    theta_log, theta_new = rng.normal(0, 0.3, policy.theta_shape), rng.normal(0, 0.3, policy.theta_shape)
    reward_weights = rng.normal(0, 1, (STATE_SIZE + 1, ACTIONS))
    chunks = []
    for _ in range(POOL):
        states = rng.normal(size=(CHUNK, STATE_SIZE))
        phi = phi_of(states)
        masks: list[list[list[int]] | None] = [None] * CHUNK
        if masked:  # 6 of the 10 actions allowed, a different 6 for every decision
            masks = [[sorted(rng.choice(ACTIONS, 6, replace=False).tolist())] for _ in range(CHUNK)]
        allowed = mask_from_indices((ACTIONS,), masks)
        _, actions, probability = policy.decide(
            theta_log, phi, rng, np.zeros(CHUNK, bool), allowed, LOGGING_FLOOR
        )
        mean = (phi @ reward_weights)[np.arange(CHUNK), actions[:, 0]]
        rewards = mean + rng.normal(0, 1, CHUNK)
        chunks.append(LogChunk(states, actions, probability, rewards, masks))
    candidates = [
        Candidate("theta", "sample", theta_new),
        Candidate("theta", "greedy", theta_new),
        Candidate("uniform"),
    ]
    return SyntheticLog(chunks, candidates)


def baseline_seconds(log: SyntheticLog, decisions: int) -> float:
    """service.rl's features of every row twice, and its masks and distributions of every candidate once."""
    policy = SoftmaxLinearPolicy((ACTIONS,), STATE_SIZE + 1)
    phi_of = make_feature_map("identity", bias=True)
    t0 = time.process_time()
    for chunk in log.factory(decisions)():
        phi_of(chunk.states)
    for chunk in log.factory(decisions)():
        phi, allowed = phi_of(chunk.states), mask_from_indices((ACTIONS,), chunk.allowed)
        for c in log.candidates:
            theta = policy.zeros() if c.theta is None else c.theta
            policy.distributions(theta, phi, allowed, c.min_probability, greedy=c.mode == "greedy")
    return time.process_time() - t0


def run_engine(log: SyntheticLog, decisions: int) -> tuple[float, float, float, EvaluationResult]:
    """(wall seconds, CPU seconds, peak MiB by tracemalloc, result); the timed run is not traced."""
    t0, c0 = time.perf_counter(), time.process_time()
    result = evaluate(SHAPE, log.candidates, log.factory(decisions), seed=1)
    seconds, cpu = time.perf_counter() - t0, time.process_time() - c0
    tracemalloc.start()
    evaluate(SHAPE, log.candidates, log.factory(decisions), seed=1)
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return seconds, cpu, peak / 2**20, result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--decisions", type=int, nargs="+", default=[100_000, 1_000_000])
    parser.add_argument("--masked", action="store_true", help="every decision with a mask of 6 actions")
    args = parser.parse_args()
    log = synthetic_log(masked=args.masked)
    print(
        f"{ACTIONS} actions, {STATE_SIZE + 1} features, {len(log.candidates)} candidates, chunks of {CHUNK}"
        + (", every decision masked (6 of 10 allowed)" if args.masked else "")
    )
    for decisions in args.decisions:
        base = baseline_seconds(log, decisions)
        seconds, cpu, peak, result = run_engine(log, decisions)
        dr = result.candidates[0].estimates["dr"]
        print(
            f"{decisions:>9} decisions: engine {seconds:6.2f} s wall, {cpu:6.2f} s CPU "
            f"({decisions / seconds:,.0f} decisions/s), "
            f"CPU {cpu / base:4.1f}x the baseline's ({base:.2f} s), peak {peak:6.1f} MiB; "
            f"candidate 1 DR {dr.estimate:.4f} [{dr.low:.4f}, {dr.high:.4f}]"
        )


if __name__ == "__main__":
    main()
