"""How many epochs Puck World training needs before 90% of trajectories reach the target.

For each configuration and seeds 0-9, from the article's bad theta: the first epoch at which
the mean fraction of trajectories reaching the target over the last 10 epochs is >= 0.9.
Usage: python bench/epochs_to_reach.py
"""

from __future__ import annotations

import statistics

from service.rl import Trainer, TrainingConfig

CONFIGS = {
    "article rule (probability, 1 trajectory per update, alpha 0.5)": TrainingConfig(epochs=400),
    "log_probability, 16 trajectories per update": TrainingConfig(
        epochs=400, objective="log_probability", trajectories_per_update=16
    ),
}


def epochs_to_reach(config: TrainingConfig, seed: int, fraction: float = 0.9, window: int = 10) -> int | None:
    recent: list[float] = []
    for record in Trainer(config, seed=seed).run():
        recent = [*recent, record.reached_fraction][-window:]
        if len(recent) == window and sum(recent) / window >= fraction:
            return record.epoch
    return None


def main() -> None:
    for name, config in CONFIGS.items():
        epochs = [epochs_to_reach(config, seed) for seed in range(10)]
        done = [e for e in epochs if e is not None]
        print(
            f"{name}: median {statistics.median(done)} epochs (range {min(done)}-{max(done)}), "
            f"{len(done)}/10 seeds reached 90% within {config.epochs}; per seed {epochs}"
        )


if __name__ == "__main__":
    main()
