"""The JSON of a batch decision's answer, written from its columns without an object per decision.

A batch of 256 decisions answers some 60 KB of JSON. Built as dicts (one per decision and one per
head of each) and handed to `orjson.dumps`, it was a fifth of the batch's time; here every field
is a column: orjson writes each column of numbers once (the probabilities straight from the
engine's arrays), the texts are cut at their separators, and one `str.join` interleaves them with
the constant text between them, so no step runs Python code per decision. The text is the one
`orjson.dumps` writes for `DecisionBatchOut`'s shape of `router.decision_body` of each decision,
byte for byte (tests/policies/test_batch_decisions.py compares them).
"""

from __future__ import annotations

from typing import Any

import orjson

from service.policies.writes import DecisionsMade

_NUMPY = orjson.OPT_SERIALIZE_NUMPY


def decisions_json(made: DecisionsMade) -> bytes:
    """``{"decisions": [...]}``, each decision as `router.decision_body` shapes a single one."""
    n = len(made.joint)
    ids = ["null"] * n if made.ids is None else _items(made.ids)
    # (the constant text before a column, the column: one text per decision)
    segments = [(',{"id":', ids)]
    before = (
        f',"policy_id":{_text(made.policy_id)},"policy_version":{made.policy_version},'
        f'"recorded":{_text(made.recorded)},"heads":['
    )
    for h, ((name, labels), chosen, prs) in enumerate(
        zip(made.heads, made.actions, made.probabilities, strict=True)
    ):
        before += ("]}," if h else "") + f'{{"name":{_text(name)},"index":'
        # the index, the label and the next key depend on the action only: one text per action
        by_action = [f'{a},"label":{_text(label)},"probabilities":[' for a, label in enumerate(labels)]
        segments += [(before, list(map(by_action.__getitem__, chosen))), ("", _rows(prs))]
        before = ""
    segments.append((']}],"probability":', _items(made.joint)))
    tail = ',"episode_id":null,"step":null}'
    if made.episode_ids is not None and made.steps is not None:
        segments += [(',"episode_id":', _items(made.episode_ids)), (',"step":', _items(made.steps))]
        tail = "}"
    columns = [c for before, values in segments for c in ([[before] * n] if before else []) + [values]]
    columns.append([tail] * n)
    width = len(columns)
    text = [""] * (width * n)
    for j, values in enumerate(columns):
        text[j::width] = values  # the columns interleaved, at C speed
    text[0] = '{"decisions":[{"id":'  # the first decision's opening, without a comma before it
    return ("".join(text) + "]}").encode()


def _text(value: Any) -> str:
    return orjson.dumps(value).decode()


def _items(values: list[Any]) -> list[str]:
    """Each value's JSON, from one call; for values whose JSON holds no comma (numbers, null, ids)."""
    return orjson.dumps(values).decode()[1:-1].split(",")


def _rows(values: Any) -> list[str]:
    """Each row's JSON without its brackets, from one call (a 2-d array or lists of numbers)."""
    return orjson.dumps(values, option=_NUMPY).decode()[2:-2].split("],[")
