"""Personalizer's learning settings (`configurations/policy`): a name and Vowpal Wabbit's arguments.

The arguments are read by the one reader of VW command lines, service/personalizer/vw_arguments.py,
which says what each flag means here. `configurations/policy` also requires `--cb_explore_adf` (the
contextual bandit over a request's actions, as Personalizer's policies all were) and keeps the flags
that change nothing here verbatim (`--power_t 0`, `--cb_type`, `--dsjson`, `--l1`, ...).

The arguments are reported rebuilt from the loop (`--cb_explore_adf --epsilon E -b N`, the
interactions, then `--softmax --lambda L` and `-l X` where the loop's learner differs from the
recommended one, then the kept flags), so they say what is in force even after the service
configuration changed a setting they name.
"""

from __future__ import annotations

from dataclasses import dataclass
from decimal import Decimal
from typing import Any

from service.learners import RECOMMENDED
from service.personalizer import vw_arguments
from service.rl.hashing import DEFAULT_BITS, WILDCARD
from service.rl.learner import LearnerSettings

DEFAULT_NAME = "default"
ALGORITHM = "--cb_explore_adf"
ALL_PAIRS = [[WILDCARD, WILDCARD]]
_FULL_NAME = "--experimental_full_name_interactions"


class PolicyError(ValueError):
    """Arguments this service cannot honour: the message says why."""


@dataclass(frozen=True)
class PolicySettings:
    """What a policy's arguments set on the loop."""

    bits: int
    interactions: list[list[str]]
    exploration_percentage: float | None  # None: absent, the loop's stays
    extra: str  # the flags kept and not used, in their order
    learner: dict[str, Any]  # the LearnerSpec fields the arguments set (--softmax, --lambda, -l)


def percentage_of(fraction: float | str) -> float:
    """`explorationPercentage` from Personalizer's fraction, exactly (0.2 gives 20.0, not 20.0000...04)."""
    return float(Decimal(str(fraction)) * 100)


def fraction_of(percentage: float) -> float:
    return float(Decimal(repr(percentage)) / 100)


def parse_arguments(arguments: str) -> PolicySettings:
    """The settings in `arguments`; PolicyError for arguments this service refuses."""
    try:
        read = vw_arguments.read(arguments)
    except vw_arguments.ArgumentsError as exc:
        raise PolicyError(f"{exc}.") from None
    if not read.algorithm:
        raise PolicyError(f"The learning policy must contain {ALGORITHM} (this service's only algorithm).")
    return PolicySettings(
        bits=DEFAULT_BITS if read.bits is None else read.bits,
        interactions=[] if read.interactions is None else read.interactions,
        exploration_percentage=None if read.epsilon is None else percentage_of(read.epsilon),
        extra=" ".join(read.kept),
        learner=read.learner_changes(),
    )


def render_arguments(
    *,
    bits: int,
    interactions: list[list[str]],
    exploration_percentage: float,
    extra: str | None,
    learner: LearnerSettings = RECOMMENDED,
) -> str:
    """The arguments in force: the honoured flags from the loop's settings (the learner's where
    it differs from the recommended one), then the kept ones."""
    parts = [ALGORITHM, "--epsilon", f"{fraction_of(exploration_percentage):.15g}", "-b", str(bits)]
    for context, action in interactions:
        if [context, action] == ALL_PAIRS[0]:
            parts += ["-q", "::"]
        else:
            parts += [_FULL_NAME, f"{context}|{action}"]
    if learner.kind == "softmax_regression" and learner.temperature != RECOMMENDED.temperature:
        parts += ["--softmax", "--lambda", f"{learner.temperature:.15g}"]
    if learner.learning_rate != RECOMMENDED.learning_rate:
        parts += ["-l", f"{learner.learning_rate:.15g}"]
    if extra:
        parts.append(extra)
    return " ".join(parts)
