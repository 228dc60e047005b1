"""Personalizer's learning settings (`configurations/policy`): a name and Vowpal Wabbit's arguments.

Personalizer trained Vowpal Wabbit with these arguments; this service learns with its own rule, so
it reads from them only the flags whose meaning is the same here, and keeps the rest:

* honoured: `--cb_explore_adf` (required: the contextual bandit over a request's actions),
  `--epsilon E` (the exploration, the service configuration's `explorationPercentage` as a
  fraction; absent: unchanged), `-b N` / `--bit_precision N` (the hash's bits; absent: 18, VW's
  default), `-q ::` / `--quadratic ::` (every context namespace crossed with every action
  namespace; absent: no interactions, as in VW) and `--experimental_full_name_interactions c|a`
  (the pair of namespaces named in full, `*` matching any);
* refused (400): another algorithm (`--cats`, `--ccb_explore_adf`, `--slates`, no
  `--cb_explore_adf`), `-q` crossing namespaces by their first letters (the features are hashed by
  full namespace name here), `--cubic` and `--interactions`, and values that are not numbers;
* kept verbatim and not used: everything else (`-l`, `--power_t`, `--cb_type`, `--l1`,
  `--dsjson`, ...). VW's `-l` in particular is its own learner's rate, not this rule's
  `learningRate` (Personalizer's default `-l 0.001` would all but stop this rule learning).

The arguments are reported rebuilt from the loop (`--cb_explore_adf --epsilon E -b N` and the
interactions, then the kept flags), so they say what is in force even after the service
configuration changed a setting they name.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from decimal import Decimal, InvalidOperation

from service.rl.hashing import DEFAULT_BITS, MAX_BITS, MIN_BITS, WILDCARD

DEFAULT_NAME = "default"
ALGORITHM = "--cb_explore_adf"
ALL_PAIRS = [[WILDCARD, WILDCARD]]

_FLAG = re.compile(r"^--?[A-Za-z_]")
_REFUSED_ALGORITHMS = ("--cats", "--cats_pdf", "--ccb_explore_adf", "--slates", "--cb_adf", "--cb")
_BITS = ("-b", "--bit_precision")
_QUADRATIC = ("-q", "--quadratic")
_FULL_NAME = "--experimental_full_name_interactions"
_REFUSED_INTERACTIONS = ("--cubic", "--interactions")


class PolicyError(ValueError):
    """Arguments this service cannot honour: the message says why."""


@dataclass(frozen=True)
class PolicySettings:
    """What a policy's arguments set on the loop."""

    bits: int
    interactions: list[list[str]]
    exploration_percentage: float | None  # None: absent, the loop's stays
    extra: str  # the flags kept and not used, in their order


def percentage_of(fraction: float | str) -> float:
    """`explorationPercentage` from Personalizer's fraction, exactly (0.2 gives 20.0, not 20.0000...04)."""
    return float(Decimal(str(fraction)) * 100)


def fraction_of(percentage: float) -> float:
    return float(Decimal(repr(percentage)) / 100)


def parse_arguments(arguments: str) -> PolicySettings:
    """The settings in `arguments`; PolicyError for arguments this service refuses."""
    tokens = _tokens(arguments)
    flags = [flag for flag, _ in tokens]
    refused = [flag for flag in flags if flag in _REFUSED_ALGORITHMS]
    if refused:
        raise PolicyError(f"{refused[0]} is not served: this service learns with {ALGORITHM} only.")
    if ALGORITHM not in flags:
        raise PolicyError(f"The learning policy must contain {ALGORITHM} (this service's only algorithm).")
    bits, epsilon = DEFAULT_BITS, None
    interactions: list[list[str]] = []
    extra: list[str] = []
    for flag, value in tokens:
        if flag in _REFUSED_INTERACTIONS:
            raise PolicyError(f"{flag} is not served: use -q :: or {_FULL_NAME} context|action.")
        if flag == ALGORITHM:
            if value is not None:
                extra.append(value)  # a stray word after a switch: kept, as VW would ignore it
        elif flag == "--epsilon":
            epsilon = _number(flag, value)
            if not 0 <= epsilon <= 1:
                raise PolicyError(f"--epsilon must be between 0 and 1, not {value}.")
        elif flag in _BITS:
            bits = int(_number(flag, value))
            if bits != _number(flag, value) or not MIN_BITS <= bits <= MAX_BITS:
                raise PolicyError(f"{flag} must be a whole number from {MIN_BITS} to {MAX_BITS}: {value}.")
        elif flag in _QUADRATIC:
            if value != "::":
                raise PolicyError(
                    f"{flag} {value or ''} crosses namespaces by their first letters, which this service "
                    f"does not (it hashes full namespace names): use {flag} :: (every pair) or "
                    f"{_FULL_NAME} context|action."
                )
            interactions.append([WILDCARD, WILDCARD])
        elif flag == _FULL_NAME:
            pair = (value or "").split("|")
            if len(pair) != 2 or not all(pair):
                raise PolicyError(f"{_FULL_NAME} takes two namespace names: context|action, not {value}.")
            interactions.append(pair)
        else:
            extra.extend([flag] if value is None else [flag, value])
    unique = [list(p) for p in dict.fromkeys(tuple(p) for p in interactions)]
    return PolicySettings(
        bits=bits,
        interactions=ALL_PAIRS if ALL_PAIRS[0] in unique else unique,
        exploration_percentage=None if epsilon is None else percentage_of(_value(tokens, "--epsilon")),
        extra=" ".join(extra),
    )


def render_arguments(
    *, bits: int, interactions: list[list[str]], exploration_percentage: float, extra: str | None
) -> str:
    """The arguments in force: the honoured flags from the loop's settings, then the kept ones."""
    parts = [ALGORITHM, "--epsilon", f"{fraction_of(exploration_percentage):.15g}", "-b", str(bits)]
    for context, action in interactions:
        if [context, action] == ALL_PAIRS[0]:
            parts += ["-q", "::"]
        else:
            parts += [_FULL_NAME, f"{context}|{action}"]
    if extra:
        parts.append(extra)
    return " ".join(parts)


def _tokens(arguments: str) -> list[tuple[str, str | None]]:
    """(flag, value) pairs: a value is the next word when it is not a flag; `--f=v` and `-b18` too."""
    words = arguments.split()
    pairs: list[tuple[str, str | None]] = []
    i = 0
    while i < len(words):
        word = words[i]
        if not _FLAG.match(word):
            raise PolicyError(f"{word!r} is not a Vowpal Wabbit argument (a flag such as --epsilon).")
        flag, value = word, None
        if word.startswith("--") and "=" in word:
            flag, value = word.split("=", 1)
        elif not word.startswith("--") and len(word) > 2:  # a short flag with its value: -b18, -q::
            flag, value = word[:2], word[2:]
        elif i + 1 < len(words) and not _FLAG.match(words[i + 1]):
            value = words[i + 1]
            i += 1
        pairs.append((flag, value))
        i += 1
    return pairs


def _number(flag: str, value: str | None) -> float:
    try:
        number = Decimal(value or "")
    except InvalidOperation:
        raise PolicyError(f"{flag} takes a number, not {value!r}.") from None
    if not number.is_finite():
        raise PolicyError(f"{flag} takes a finite number, not {value!r}.")
    return float(number)


def _value(tokens: list[tuple[str, str | None]], flag: str) -> str:
    return next(v for f, v in reversed(tokens) if f == flag and v is not None)
