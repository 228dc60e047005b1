"""Benchmark of the learning engine against the article's code, side by side on this machine.

Measures, in one run:

1. environment steps per second of (a) the fixed baseline ``article_port.py`` run as it is in a
   subprocess, (b) our trainer with the article's rule (one trajectory per update), (c) our
   vectorised trainer with 1,024 trajectories per update; (b) and (c) as ratios to (a);
2. the training time to solve Puck World from the article's bad theta, for the article's rule and for
   a few faster configurations (solved: over 1,000 sampled evaluation episodes at least 95% reach the
   target and their mean length is within 15% of the mean shortest possible, ``max(|dx|, |dy|) / 2``);
3. the peak memory of (c) (tracemalloc peak of one update, and the process's ru_maxrss).

Usage: ``python bench/training.py [--baseline PATH] [--json]``.
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
import tracemalloc
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from service.rl.reinforce import Trainer, TrainingConfig
from service.rl.rollouts import evaluate

DEFAULT_BASELINE = Path(__file__).resolve().parents[1] / ".." / "shared" / "reference" / "article_port.py"
EVALUATION_SEED = 12345
SOLVE_CANDIDATES: dict[str, TrainingConfig] = {
    "log_probability, 1 trajectory, alpha 1": TrainingConfig(objective="log_probability", learning_rate=1.0),
    "log_probability, 1 trajectory, alpha 2": TrainingConfig(objective="log_probability", learning_rate=2.0),
    "log_probability, 8 trajectories, alpha 4": TrainingConfig(
        objective="log_probability", trajectories_per_update=8, learning_rate=4.0
    ),
}


def baseline_steps_per_s(path: Path, epochs: int, seed: int) -> dict[str, Any]:
    """Run the article port unchanged and read its JSON line."""
    out = subprocess.run(
        [sys.executable, str(path), str(epochs), str(seed)], check=True, capture_output=True, text=True
    )
    result: dict[str, Any] = json.loads(out.stdout.strip().splitlines()[-1])
    return {"steps": result["steps"], "seconds": result["seconds"], "steps_per_s": result["steps_per_s"]}


def engine_steps_per_s(config: TrainingConfig, seeds: list[int], epochs: int) -> dict[str, Any]:
    """Train ``epochs`` epochs per seed from the article's bad theta; total steps over total time."""
    steps, seconds = 0, 0.0
    for seed in seeds:
        trainer = Trainer(config, seed=seed)
        start = time.perf_counter()
        for _ in trainer.run(epochs=epochs):
            pass
        seconds += time.perf_counter() - start
        steps += trainer.total_steps
    return {"steps": steps, "seconds": seconds, "steps_per_s": steps / seconds}


@dataclass
class SolveResult:
    solved: bool
    epochs: int
    env_steps: int
    train_seconds: float
    wall_seconds: float
    reached_fraction: float
    length_ratio: float


def time_to_solve(config: TrainingConfig, *, seed: int, evaluate_every: int, max_epochs: int) -> SolveResult:
    """Train, evaluating every ``evaluate_every`` epochs; training time excludes the evaluations."""
    trainer = Trainer(config, seed=seed)
    train_seconds, wall_start = 0.0, time.perf_counter()
    while True:
        start = time.perf_counter()
        for _ in trainer.run(epochs=evaluate_every):
            pass
        train_seconds += time.perf_counter() - start
        rng = np.random.default_rng(EVALUATION_SEED)
        result = evaluate(trainer.policy, trainer.theta, rng, episodes=1000, params=config.puck_world)
        if result.solved() or trainer.epoch >= max_epochs:
            return SolveResult(
                solved=result.solved(),
                epochs=trainer.epoch,
                env_steps=trainer.total_steps,
                train_seconds=train_seconds,
                wall_seconds=time.perf_counter() - wall_start,
                reached_fraction=result.reached_fraction,
                length_ratio=result.length_ratio,
            )


def vector_peak_memory(trajectories: int, seed: int) -> int:
    """tracemalloc peak (bytes) of one vectorised update, the trainer already built."""
    trainer = Trainer(TrainingConfig(epochs=2, trajectories_per_update=trajectories), seed=seed)
    tracemalloc.start()
    for _ in trainer.run(epochs=1):
        pass
    _, peak = tracemalloc.get_traced_memory()
    tracemalloc.stop()
    return peak


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--baseline", type=Path, default=DEFAULT_BASELINE, help="path to article_port.py")
    parser.add_argument("--baseline-epochs", type=int, default=100, help="epochs the baseline trains")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--single-seeds", type=int, default=5, help="seeds of 100 epochs for (b)")
    parser.add_argument("--vector-epochs", type=int, default=10, help="epochs of 1,024 trajectories for (c)")
    parser.add_argument("--json", action="store_true", help="print one JSON object instead of text")
    args = parser.parse_args(argv)
    if not args.baseline.exists():
        parser.error(f"baseline not found: {args.baseline} (use --baseline PATH)")

    report: dict[str, Any] = {}
    base = baseline_steps_per_s(args.baseline.resolve(), args.baseline_epochs, args.seed)
    single = engine_steps_per_s(
        TrainingConfig(), list(range(args.seed, args.seed + args.single_seeds)), args.baseline_epochs
    )
    vector = engine_steps_per_s(TrainingConfig(trajectories_per_update=1024), [args.seed], args.vector_epochs)
    report["steps_per_s"] = {
        "a_article_port": base["steps_per_s"],
        "b_engine_single": single["steps_per_s"],
        "c_engine_vectorised_1024": vector["steps_per_s"],
    }
    report["ratio_to_baseline"] = {
        "b_engine_single": single["steps_per_s"] / base["steps_per_s"],
        "c_engine_vectorised_1024": vector["steps_per_s"] / base["steps_per_s"],
    }
    solves = {"article rule (probability, 1 trajectory, alpha 0.5)": time_to_solve(
        TrainingConfig(), seed=args.seed, evaluate_every=10, max_epochs=2000
    )}  # fmt: skip
    for name, config in SOLVE_CANDIDATES.items():
        solves[name] = time_to_solve(config, seed=args.seed, evaluate_every=1, max_epochs=500)
    solved = {k: v for k, v in solves.items() if v.solved and not k.startswith("article")}
    fastest = min(solved, key=lambda k: solved[k].train_seconds) if solved else None
    report["time_to_solve"] = {k: vars(v) for k, v in solves.items()}
    report["fastest_configuration"] = fastest
    report["peak_memory_c"] = {
        "tracemalloc_peak_bytes": vector_peak_memory(1024, args.seed),
        "ru_maxrss_kib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss,
    }

    if args.json:
        print(json.dumps(report))
        return 0
    sps, ratio = report["steps_per_s"], report["ratio_to_baseline"]
    print("environment steps per second (Puck World, training from the article's bad theta)")
    print(f"  (a) article_port.py, {args.baseline_epochs} epochs:        {sps['a_article_port']:>12,.0f}")
    print(f"  (b) engine, article rule, 1 trajectory:  {sps['b_engine_single']:>12,.0f}"
          f"   {ratio['b_engine_single']:8.1f} x (a)")  # fmt: skip
    print(f"  (c) engine, vectorised, 1,024 per update:{sps['c_engine_vectorised_1024']:>12,.0f}"
          f"   {ratio['c_engine_vectorised_1024']:8.1f} x (a)")  # fmt: skip
    print("time to solve (>= 95% reached, mean length <= 1.15 x shortest, 1,000 sampled episodes)")
    for name, r in solves.items():
        status = "solved" if r.solved else "NOT solved"
        print(f"  {name}: {status} after {r.epochs} epochs, {r.env_steps:,} steps, "
              f"{r.train_seconds:.3f} s training ({r.wall_seconds:.2f} s with evaluations); "
              f"reached {r.reached_fraction:.1%}, length {r.length_ratio:.3f} x shortest")  # fmt: skip
    print(f"  fastest configuration: {fastest}")
    mem = report["peak_memory_c"]
    print(f"peak memory of (c): tracemalloc {mem['tracemalloc_peak_bytes'] / 2**20:.1f} MiB per update, "
          f"process ru_maxrss {mem['ru_maxrss_kib'] / 1024:.1f} MiB")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
