"""A chunk's JSON texts read at once, for the offline evaluation's reader (offline_events.py): the
numbers of its contexts by one regex, and the probabilities of its rankings by numpy.

Contexts. Every event of a log may have a context of its own, yet an application's contexts mostly
differ in their numbers: the same keys and strings, another age. `split` cuts the texts of a chunk
(one regex over them laid end to end) into each text's *form*, the text with each number that is
an object member's value replaced by a mark, and those numbers. A form that comes a second time
is read once (`EventReader._form`): where each of its marks lands among the context's hashed
features (a form seen once, as one holding a user's id, is not: its text is read whole). A text
whose form is known then has its features without being parsed: the form's, with its own numbers
in their places. The regex marks a number only after ``":`` (a key's end, in a text without
escapes) and before ``,`` or ``}``: a whole JSON number, an object member's value, as orjson writes
it (no spaces: a text written with them keeps its numbers in its form, which is then the text
itself). A zero stays in the form (``flatten`` drops a zero feature, so it changes the features'
shape). What a form cannot say is left to the text's own reading (`EventReader._context`): a number
that reads as zero or not finite (``1e-400``, ``1e400``), a text with a backslash (an escaped quote
could put ``":`` inside a string), a form that is not the common shape.

Rankings. A ranking lists ``{"id", "probability"}`` in served order (chosen first, then by
probability: no two events need share an order), so each one is parsed (orjson, in one C loop
over the chunk's), and the matching of its ids to the event's offered actions is numpy over the
chunk (one sort and one search, not a dict per event): `served_of` gives what a
per-event ``dict(zip(ids, probabilities))`` looked up for each offered id gave (0 where the ranking
does not list it, an id listed twice its last probability). (Cutting the rankings at their
numbers by a regex too, the pieces between them naming the ids, was measured slower than orjson:
2.4 against 1.6 us an event, 2026-12-25.)
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from dataclasses import dataclass
from itertools import chain, repeat
from operator import contains, itemgetter, methodcaller
from typing import Any

import numpy as np
import orjson

from service.rl.policy import BoolArray, FloatArray, IntArray

_NUMBER = r"-?(?:0|[1-9][0-9]*)(?:\.[0-9]+)?(?:[eE][-+]?[0-9]+)?"
# ": then a number with a non-zero digit before any exponent, then , or }: a member's value.
_SLOT = r'":(?=-?[0.]*[1-9])(' + _NUMBER + r")(?=[,}])"


@dataclass(frozen=True)
class _Syntax:
    """What `split` cuts texts of one type (str or bytes) with."""

    slot: re.Pattern[Any]
    mark: Any  # stands for a number in a form: a control character, which no JSON text holds unescaped
    separator: Any  # between two texts laid end to end: another
    escape: Any


_SYNTAX = {
    str: _Syntax(re.compile(_SLOT), "\x01", "\x00", "\\"),
    bytes: _Syntax(re.compile(_SLOT.encode()), b"\x01", b"\x00", b"\\"),
}


@dataclass(frozen=True)
class Split:
    """A chunk's context texts as forms and numbers: text i's numbers are
    ``numbers[starts[i]:starts[i + 1]]``, in the order of its marks."""

    forms: list[Any]  # str or bytes, as the texts
    numbers: FloatArray
    starts: IntArray  # (n + 1,)
    readable: BoolArray  # (n,): no backslash, and every number finite and not zero


def split(texts: Sequence[str | bytes]) -> Split | None:
    """The texts' forms and numbers; None when they cannot be split (not all str or all bytes, or a
    text holding a mark or the separator: not JSON)."""
    syntax = _SYNTAX.get(type(texts[0])) if texts else None
    if syntax is None:
        return None
    try:
        joined: Any = syntax.separator.join(texts)  # TypeError: str and bytes mixed
    except TypeError:
        return None
    if syntax.mark in joined:
        return None
    parts = syntax.slot.split(joined)
    forms = syntax.mark.join(parts[0::2]).split(syntax.separator)
    if len(forms) != len(texts):  # a text held the separator
        return None
    numbers = np.array(list(map(float, parts[1::2])), dtype=np.float64)
    counts = np.fromiter(map(methodcaller("count", syntax.mark), forms), np.int64, len(forms))
    starts = np.zeros(len(forms) + 1, dtype=np.int64)
    np.cumsum(counts, out=starts[1:])
    readable = np.ones(len(forms), dtype=np.bool_)
    bad = ~(np.isfinite(numbers) & (numbers != 0.0))
    if bad.any():
        readable[np.repeat(np.arange(len(forms)), counts)[bad]] = False
    if syntax.escape in joined:
        readable &= ~np.fromiter(map(contains, texts, repeat(syntax.escape)), np.bool_, len(texts))
    return Split(forms, numbers, starts, readable)


def mark_count(form: str | bytes) -> int:
    return form.count(_SYNTAX[type(form)].mark)


def sentinel_text(form: str | bytes, numbers: Sequence[int]) -> bytes:
    """The form with these numbers in its marks' places (to read a form with numbers of its own)."""
    pieces = (form if isinstance(form, bytes) else form.encode()).split(b"\x01")
    out = [pieces[0]]
    for x, piece in zip(numbers, pieces[1:], strict=True):
        out += (b'":', str(x).encode(), piece)
    return b"".join(out)


_ID, _PROBABILITY = itemgetter("id"), itemgetter("probability")


def loads(text: str | bytes) -> Any:
    """A JSON text of the log. The standard library's reader where orjson's refuses (NaN and
    Infinity, which ``json.dumps`` writes): ``flatten`` then refuses those features, as before."""
    try:
        return orjson.loads(text)
    except orjson.JSONDecodeError:
        return json.loads(text)


def loads_all(texts: Sequence[str | bytes]) -> list[Any]:
    """Each text as `loads` reads it (orjson's loop in C, unless a text needs the fallback)."""
    try:
        return list(map(orjson.loads, texts))
    except orjson.JSONDecodeError:
        return [loads(t) for t in texts]


def served_of(rankings: list[Any], ids: dict[str, int], groups: IntArray, sizes: IntArray) -> FloatArray:
    """The probability of each offered action (event i's are its ``sizes[i]`` entries of ``groups``,
    their ids' numbers in ``ids``) in event i's ranking (``rankings[i]``, parsed)."""
    entries = list(chain.from_iterable(rankings))
    listed = np.fromiter(map(len, rankings), np.int64, len(rankings))
    names = list(map(_ID, entries))
    number = np.fromiter(map(ids.get, names, repeat(-1)), np.int64, len(entries))
    for k in np.flatnonzero(number < 0).tolist():  # not a string (a number: str() names it), or not offered
        number[k] = ids.get(str(names[k]), -1)
    probability = np.fromiter(map(float, map(_PROBABILITY, entries)), np.float64, len(entries))
    width = np.int64(len(ids) + 1)
    n = np.arange(len(rankings), dtype=np.int64)
    known = number >= 0  # an id that no kept event offers cannot be looked up
    keys = (np.repeat(n, listed) * width + number)[known]
    probability = probability[known]
    order = np.argsort(keys, kind="stable")  # equal keys (an id listed twice) keep their order
    keys, probability = keys[order], probability[order]
    wanted = np.repeat(n, sizes) * width + groups
    at = np.searchsorted(keys, wanted, side="right") - 1  # the last entry of that key
    found = at >= 0
    found[found] = keys[at[found]] == wanted[found]
    out = np.zeros(len(wanted))
    out[found] = probability[at[found]]
    return out
