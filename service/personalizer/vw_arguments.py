"""The one reader of Vowpal Wabbit command lines: Personalizer's learning policies as this service's settings.

Personalizer's learning policies were VW command lines, e.g. its default
`--cb_explore_adf --epsilon 0.2 --power_t 0 -l 0.001 --cb_type mtr -q ::`. `read` turns one into
the settings whose flag means the same here; `configurations/policy` (service/personalizer/policy.py)
and offline evaluation's candidates (`parse_arguments`) both use it.

| Option | Here |
|---|---|
| `--cb_explore_adf`, `--cb_adf` | the problem this service solves (actions with features) |
| `--epsilon E` | the exploration: `explorationPercentage` = 100 E (absent: unchanged) |
| `-l X`, `--learning_rate X` | the learner's `learning_rate` (eta of the normalised adaptive step) |
| `--softmax`, `--lambda L` | the `softmax_regression` learner with `temperature` L |
| `-b N`, `--bit_precision N` | bits of the hash |
| `-q ::`, `--quadratic ::` | every context x action namespace pair; without `-q`, none (as VW) |
| `--experimental_full_name_interactions c\\|a` | that pair of namespaces, named in full (`*` any) |
| `--power_t P` | kept verbatim, not used (an evaluation candidate's must be 0) |
| `--cb_type T`, `--dsjson`, `--quiet`, `--save_resume`, ... | kept verbatim, no effect here |

Refused, naming why: another algorithm (`--cats`, `--ccb_explore_adf`, `--slates`, `--cb`), an
explorer this service does not have (`--squarecb`, `--regcb`, `--bag`, `--cover`, ...), `-q` with
namespace letters (VW matches namespaces by their first letter; this service's interactions name
whole namespaces), `--cubic`, `--interactions`, and values that are not numbers.
"""

from __future__ import annotations

import re
import shlex
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
from typing import Any

from service.rl.hashing import DEFAULT_BITS, MAX_BITS, MIN_BITS, WILDCARD

DEFAULT_EPSILON = 0.05
DEFAULT_LEARNING_RATE = 0.5
ALGORITHMS = ("--cb_explore_adf", "--cb_adf")
SWITCHES = (
    *ALGORITHMS,
    "--softmax",
    "--dsjson",
    "--quiet",
    "--save_resume",
    "--preserve_performance_counters",
)
WITH_VALUE = ("--epsilon", "-l", "--learning_rate", "--lambda", "-b", "--bit_precision", "-q", "--quadratic",
              "--power_t", "--cb_type", "--experimental_full_name_interactions")  # fmt: skip
NO_EFFECT = (
    "--dsjson",
    "--quiet",
    "--save_resume",
    "--preserve_performance_counters",
    "--cb_type",
    "--power_t",
)
_FLAG = re.compile(r"^--?[A-Za-z_]")
_OTHER_ALGORITHMS = ("--cats", "--cats_pdf", "--ccb_explore_adf", "--slates", "--cb")
_OTHER_EXPLORERS = ("--squarecb", "--gamma_scale", "--regcb", "--regcbopt", "--bag", "--cover", "--first",
                    "--synthcover", "--rnd")  # fmt: skip
_FULL_NAME = "--experimental_full_name_interactions"


class ArgumentsError(ValueError):
    """Arguments this service cannot learn with; the message names the option and why."""


@dataclass(frozen=True)
class VwArguments:
    """What a command line sets; None: the flag is absent."""

    algorithm: bool = False
    """`--cb_explore_adf` (or `--cb_adf`) is there."""
    bits: int | None = None
    interactions: list[list[str]] | None = None
    epsilon: str | None = None
    """`--epsilon`'s text (so that 0.2 becomes exactly 20 percent)."""
    learning_rate: float | None = None
    softmax: bool = False
    temperature: float | None = None
    kept: list[str] = field(default_factory=list)
    """Flags kept verbatim and not used, with their values, in order."""

    def learner_changes(self) -> dict[str, Any]:
        """The `LearnerSpec` fields these arguments set."""
        changes: dict[str, Any] = {}
        if self.softmax or self.temperature is not None:
            changes["kind"] = "softmax_regression"
        if self.temperature is not None:
            changes["temperature"] = self.temperature
        if self.learning_rate is not None:
            changes["learning_rate"] = self.learning_rate
        return changes


def read(arguments: str) -> VwArguments:
    """The settings of a VW command line; ArgumentsError for one this service cannot honour."""
    values: dict[str, Any] = {"kept": []}
    interactions: list[list[str]] = []
    for name, value in _tokens(arguments):
        _apply(values, interactions, name, value)
    if interactions or "q" in values:
        unique = [list(p) for p in dict.fromkeys(tuple(p) for p in interactions)]
        values["interactions"] = [[WILDCARD, WILDCARD]] if [WILDCARD, WILDCARD] in unique else unique
    values.pop("q", None)
    return VwArguments(**values)


def _apply(values: dict[str, Any], interactions: list[list[str]], name: str, value: str | None) -> None:
    if name in _OTHER_ALGORITHMS:
        raise ArgumentsError(f"{name} is not served: this service learns with --cb_explore_adf only")
    if name in _OTHER_EXPLORERS:
        raise ArgumentsError(
            f"{name} is not served: this service explores by --epsilon or --softmax --lambda"
        )
    if name in ("--cubic", "--interactions"):
        raise ArgumentsError(f"{name} is not served: use -q :: or {_FULL_NAME} context|action")
    if name in ALGORITHMS:
        values["algorithm"] = True
    elif name == "--softmax":
        values["softmax"] = True
    elif name == "--epsilon":
        if not 0.0 <= _number(name, value) <= 1.0:
            raise ArgumentsError(f"--epsilon must be between 0 and 1, got {value}")
        values["epsilon"] = value
    elif name in ("-l", "--learning_rate", "--lambda"):
        number = _number(name, value)
        if number <= 0.0:
            raise ArgumentsError(f"{name} must be above 0, got {value}")
        values["temperature" if name == "--lambda" else "learning_rate"] = number
    elif name in ("-b", "--bit_precision"):
        bits = _number(name, value)
        if bits != int(bits) or not MIN_BITS <= bits <= MAX_BITS:
            raise ArgumentsError(f"{name} must be a whole number from {MIN_BITS} to {MAX_BITS}, got {value}")
        values["bits"] = int(bits)
    elif name in ("-q", "--quadratic"):
        if value != "::":
            raise ArgumentsError(
                f"{name} {value}: crosses namespaces by their first letters, which this service does "
                f"not (it hashes full namespace names): only `{name} ::` (every pair) or "
                f"{_FULL_NAME} context|action"
            )
        values["q"] = True
        interactions.append([WILDCARD, WILDCARD])
    elif name == _FULL_NAME:
        pair = (value or "").split("|")
        if len(pair) != 2 or not all(pair):
            raise ArgumentsError(f"{_FULL_NAME} takes two namespace names: context|action, not {value}")
        interactions.append(pair)
    else:
        values["kept"].extend([name] if value is None else [name, value])


def _tokens(arguments: str) -> list[tuple[str, str | None]]:
    """(flag, value) pairs: `--f=v`, `-b18` and `-b 18`; a known switch takes no value, a known
    flag with a value needs one, an unknown flag takes the next word unless it is a flag."""
    try:
        words = shlex.split(arguments)
    except ValueError as exc:
        raise ArgumentsError(f"the arguments cannot be split into options: {exc}") from None
    pairs: list[tuple[str, str | None]] = []
    i = 0
    while i < len(words):
        word = words[i]
        if not _FLAG.match(word):
            raise ArgumentsError(f"{word!r} is not a Vowpal Wabbit argument (a flag such as --epsilon)")
        name, value = word, None
        if word.startswith("--") and "=" in word:
            name, value = word.split("=", 1)
        elif not word.startswith("--") and len(word) > 2:  # a short flag with its value: -b18, -q::
            name, value = word[:2], word[2:]
        elif word in WITH_VALUE:
            if i + 1 >= len(words):
                raise ArgumentsError(f"{word} needs a value")
            value = words[i + 1]
            i += 1
        elif word not in SWITCHES and i + 1 < len(words) and not _FLAG.match(words[i + 1]):
            value = words[i + 1]
            i += 1
        if name in SWITCHES and value is not None:
            raise ArgumentsError(f"{name} takes no value")
        pairs.append((name, value))
        i += 1
    return pairs


def _number(name: str, value: str | None) -> float:
    try:
        number = Decimal(value or "")
    except InvalidOperation:
        raise ArgumentsError(f"{name} needs a number, got {value!r}") from None
    if not number.is_finite():
        raise ArgumentsError(f"{name} needs a finite number, got {value!r}")
    return float(number)


# -- offline evaluation's candidates --------------------------------------------------------------


def parse_arguments(arguments: str) -> dict[str, Any]:
    """An evaluation candidate's settings: bits, interactions, epsilon (VW's default 0.05 when
    absent: a candidate stands on its own) and learning_rate. Its learner is the loop's rule, so
    flags that would need another (`--softmax`, `--lambda`) or that are unknown are refused."""
    read_ = read(arguments)
    for name, value in zip(read_.kept, [*read_.kept[1:], None], strict=False):  # each flag, its next word
        if name == "--power_t" and _number(name, value) != 0.0:
            raise ArgumentsError(
                "--power_t must be 0: this service's learning rate is constant in t "
                "(its step adapts per weight)"
            )
    for name in (
        [w for w in read_.kept if w.startswith("-")]
        + (["--softmax"] if read_.softmax else [])
        + (["--lambda"] if read_.temperature is not None else [])
    ):
        if name not in NO_EFFECT:
            raise ArgumentsError(
                f"{name} is not supported; supported: --cb_explore_adf, --epsilon, -l/--learning_rate, "
                "-b/--bit_precision, -q ::, --power_t 0 (and --cb_type, --dsjson, --quiet, which change "
                "nothing)"
            )
    return {
        "bits": DEFAULT_BITS if read_.bits is None else read_.bits,
        "interactions": [] if read_.interactions is None else read_.interactions,
        "epsilon": DEFAULT_EPSILON if read_.epsilon is None else float(read_.epsilon),
        "learning_rate": DEFAULT_LEARNING_RATE if read_.learning_rate is None else read_.learning_rate,
    }


def format_arguments(settings: dict[str, Any]) -> str:
    """The VW command line of candidate settings (for the candidates this service makes)."""
    q = " -q ::" if settings["interactions"] else ""
    return (
        f"--cb_explore_adf --epsilon {settings['epsilon']:g} --power_t 0 "
        f"-l {settings['learning_rate']:g} -b {settings['bits']}{q}"
    )
