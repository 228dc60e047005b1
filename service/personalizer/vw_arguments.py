"""A Personalizer policy's `arguments` (a Vowpal Wabbit command line) read as this loop's settings.

Personalizer's learning policies were VW command lines, e.g. its default
`--cb_explore_adf --epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr -q ::`. This service learns by
the article's rule, not VW's, so only the options that have a meaning here are read; any other is
refused (400 naming it), never silently ignored, except those that change nothing here:

| Option | Here |
|---|---|
| `--cb_explore_adf`, `--cb_adf` | the problem this service solves (actions with features) |
| `--epsilon E` | the exploration floor: each allowed action gets at least E / K (default 0.05, VW's) |
| `-l X`, `--learning_rate X` | alpha of the article's update (default 0.5, VW's) |
| `-b N`, `--bit_precision N` | bits of the hash |
| `-q ::`, `--quadratic ::` | every context x action namespace pair; without `-q`, none (as VW) |
| `--power_t 0` | a constant learning rate, which ours is (another power is refused) |
| `--cb_type T`, `--dsjson`, `--quiet`, `--save_resume` | accepted, no effect |
| `--preserve_performance_counters` | accepted, no effect |

`-q` with namespace letters (`-q UA`) is refused: VW matches namespaces by their first letter, and
this service's interactions name whole namespaces (`PUT configurations/service`'s `interactions`).
"""

from __future__ import annotations

import math
import shlex
from typing import Any

from service.rl.hashing import DEFAULT_BITS, MAX_BITS, MIN_BITS, WILDCARD

DEFAULT_EPSILON = 0.05
DEFAULT_LEARNING_RATE = 0.5
ACCEPTED_FLAGS = ("--cb_explore_adf", "--cb_adf", "--dsjson", "--quiet", "--save_resume",
                  "--preserve_performance_counters")  # fmt: skip
ACCEPTED_WITH_VALUE = ("--cb_type",)


class ArgumentsError(ValueError):
    """Arguments this service cannot learn with; the message names the option."""


def parse_arguments(arguments: str) -> dict[str, Any]:
    """The learner settings of a VW command line: bits, interactions, epsilon, learning_rate."""
    try:
        tokens = shlex.split(arguments)
    except ValueError as exc:
        raise ArgumentsError(f"the arguments cannot be split into options: {exc}") from None
    settings: dict[str, Any] = {
        "bits": DEFAULT_BITS,
        "interactions": [],
        "epsilon": DEFAULT_EPSILON,
        "learning_rate": DEFAULT_LEARNING_RATE,
    }
    i = 0
    while i < len(tokens):
        option = tokens[i]
        name, _, inline = option.partition("=")
        takes_value = name in ("--epsilon", "-l", "--learning_rate", "-b", "--bit_precision", "-q",
                               "--quadratic", "--power_t", *ACCEPTED_WITH_VALUE)  # fmt: skip
        value = None
        if takes_value:
            if inline:
                value = inline
            elif i + 1 < len(tokens):
                value = tokens[i + 1]
                i += 1
            else:
                raise ArgumentsError(f"{name} needs a value")
        elif inline:
            raise ArgumentsError(f"{name} takes no value")
        _apply(settings, name, value)
        i += 1
    return settings


def _apply(settings: dict[str, Any], name: str, value: str | None) -> None:
    if name in ACCEPTED_FLAGS or name in ACCEPTED_WITH_VALUE:
        return
    if name == "--epsilon":
        epsilon = _float(name, value)
        if not 0.0 <= epsilon <= 1.0:
            raise ArgumentsError(f"--epsilon must be between 0 and 1, got {value}")
        settings["epsilon"] = epsilon
    elif name in ("-l", "--learning_rate"):
        rate = _float(name, value)
        if rate <= 0.0:
            raise ArgumentsError(f"{name} must be above 0, got {value}")
        settings["learning_rate"] = rate
    elif name in ("-b", "--bit_precision"):
        try:
            bits = int(value or "")
        except ValueError:
            raise ArgumentsError(f"{name} needs an integer, got {value!r}") from None
        if not MIN_BITS <= bits <= MAX_BITS:
            raise ArgumentsError(f"{name} must be from {MIN_BITS} to {MAX_BITS}, got {bits}")
        settings["bits"] = bits
    elif name in ("-q", "--quadratic"):
        if value != "::":
            raise ArgumentsError(
                f"{name} {value}: only `{name} ::` (every namespace pair) is supported; VW's namespace "
                "letters have no meaning here (this service's interactions name whole namespaces)"
            )
        settings["interactions"] = [[WILDCARD, WILDCARD]]
    elif name == "--power_t":
        if _float(name, value) != 0.0:
            raise ArgumentsError("--power_t must be 0: this service's learning rate is constant")
    else:
        raise ArgumentsError(
            f"{name} is not supported; supported: --cb_explore_adf, --epsilon, -l/--learning_rate, "
            "-b/--bit_precision, -q ::, --power_t 0 (and --cb_type, --dsjson, --quiet, which change nothing)"
        )


def _float(name: str, value: str | None) -> float:
    try:
        number = float(value or "")
    except ValueError:
        raise ArgumentsError(f"{name} needs a number, got {value!r}") from None
    if not math.isfinite(number):
        raise ArgumentsError(f"{name} needs a finite number, got {value!r}")
    return number


def format_arguments(settings: dict[str, Any]) -> str:
    """The VW command line of learner settings (for the candidates this service makes)."""
    q = " -q ::" if settings["interactions"] else ""
    return (
        f"--cb_explore_adf --epsilon {settings['epsilon']:g} --power_t 0 "
        f"-l {settings['learning_rate']:g} -b {settings['bits']}{q}"
    )
