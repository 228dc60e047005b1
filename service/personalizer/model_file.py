"""The loop's model: export (JSON), import, reset, properties (`GET/PUT/DELETE model`).

Personalizer's `GET model` answered a binary Vowpal Wabbit model file, which only VW reads. This
service's model is theta and the settings that give it a meaning (the hash's `bits`, the
`interactions`, the learner's settings), so the export is that, as JSON: `format`,
`formatVersion`, `settings` (with `learner`, service/learners.py), `baselineValue`, `version`,
`rewardsApplied`, `theta` (its non-zero weights: `dimension` = 2^bits, `indices`, `values`; a loop's
theta is sparse, see theta.py) and `learnerState` (null, or the normalised learner's state of the
weights it touched: `indices`, `scale`, `g2`, and `normSum`, `count`, `baseline`). An export without
`settings.learner` (made before learners) is the article's rule's.
`PUT model` takes that document back, whole: it is checked completely before anything is written,
so a bad file (400) changes nothing. Import and reset keep the events: an event still waiting for
its reward is learned from, when its reward comes, with the new theta.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import orjson
from pydantic import ValidationError

from service.db import iso_z, transaction, utcnow
from service.learners import ARTICLE, LearnerSpec, settings_to_json
from service.personalizer import repository
from service.personalizer import theta as theta_store
from service.personalizer.errors import bad_request
from service.personalizer.schemas import learner_json
from service.personalizer.service import Personalizer
from service.rl.hashing import MAX_BITS, MIN_BITS
from service.rl.learner import LearnerSettings, LearnerState

FORMAT = "pgs.personalizer.model"
FORMAT_VERSION = 1
OBJECTIVES = ("probability", "log_probability")
BASELINES = ("none", "running_mean")


def export_model(loops: Personalizer, owner: str) -> dict[str, Any]:
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        loop = repository.read_loop(session, loop_id)
        theta = theta_store.decode(loop.theta, 1 << loop.bits)
        nonzero = np.flatnonzero(theta)
        return {
            "format": FORMAT,
            "formatVersion": FORMAT_VERSION,
            "exportedAt": iso_z(utcnow()),
            "version": loop.version,
            "rewardsApplied": loop.rewards_applied,
            "settings": {
                "bits": loop.bits,
                "interactions": [list(p) for p in loop.interactions],
                "learningRate": loop.learning_rate,
                "objective": loop.objective,
                "baseline": loop.baseline_kind,
                "baselineRate": loop.baseline_rate,
                "learner": learner_json(loop.learner),
            },
            "baselineValue": loop.baseline_value,
            "theta": {
                "dimension": 1 << loop.bits,
                "indices": nonzero.tolist(),
                "values": theta[nonzero].tolist(),
            },
            "learnerState": _state_json(loop.learner_state, 1 << loop.bits),
        }


def _state_json(blob: bytes | None, dimension: int) -> dict[str, Any] | None:
    if blob is None:
        return None
    state = theta_store.decode_state(blob, dimension)
    touched = np.flatnonzero(state.scale)
    return {
        "indices": touched.tolist(),
        "scale": state.scale[touched].tolist(),
        "g2": state.g2[touched].tolist(),
        "normSum": state.norm_sum,
        "count": state.count,
        "baseline": state.baseline,
    }


def export_bytes(loops: Personalizer, owner: str) -> bytes:
    return orjson.dumps(export_model(loops, owner))


def import_model(loops: Personalizer, owner: str, raw: bytes) -> None:
    """Replaces theta and the learner's settings by an export's; 400 (nothing changed) when `raw`
    is not a whole, consistent export."""
    checked = _checked(raw)
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        loop = repository.lock_loop_fully(session, loop_id)
        loop.bits = checked.bits
        loop.interactions = checked.interactions
        loop.learning_rate = checked.learning_rate
        loop.objective = checked.objective
        loop.baseline_kind = checked.baseline
        loop.baseline_rate = checked.baseline_rate
        loop.baseline_value = checked.baseline_value
        loop.theta = theta_store.encode(checked.theta)
        loop.learner = settings_to_json(checked.learner)
        loop.learner_state = (
            None if checked.learner_state is None else theta_store.encode_state(checked.learner_state)
        )
        loop.version += 1
        loop.model_created_at = utcnow()
    theta_store.CACHE.forget(loop_id)


def reset_model(loops: Personalizer, owner: str) -> None:
    """theta back to 0 and the reward baseline to 0: learning starts over; events are kept."""
    loop_id = loops.loop(owner).id
    with transaction(loops.sessions) as session:
        loop = repository.lock_loop_fully(session, loop_id)
        loop.theta = theta_store.encode(np.zeros(1))
        loop.learner_state = None
        loop.baseline_value = 0.0
        loop.version += 1
        loop.model_created_at = utcnow()
    theta_store.CACHE.forget(loop_id)


def model_properties(loops: Personalizer, owner: str) -> dict[str, Any]:
    """`creationTime`: when the current theta started (the loop's creation, or the last reset or
    import); `lastModifiedTime`: the last update applied to it since (else its creation)."""
    loop = loops.loop(owner)  # its times are loaded (only theta is deferred): no second read
    created = loop.model_created_at or loop.created_at
    with transaction(loops.sessions) as session:
        last = repository.last_applied_at(session, loop.id, since=created)
        return {"creationTime": iso_z(created), "lastModifiedTime": iso_z(max(created, last or created))}


@dataclass(frozen=True)
class _Checked:
    """An export that passed every check: what an import writes."""

    bits: int
    interactions: list[list[str]]
    learning_rate: float
    objective: str
    baseline: str
    baseline_rate: float
    baseline_value: float
    theta: theta_store.FloatArray
    learner: LearnerSettings
    learner_state: LearnerState | None


def _number(value: Any, target: str, *, positive: bool = False) -> float:
    if isinstance(value, bool) or not isinstance(value, int | float) or not math.isfinite(value):
        raise bad_request(f"{target} must be a finite number.", target)
    if positive and value <= 0:
        raise bad_request(f"{target} must be above 0.", target)
    return float(value)


def _checked(raw: bytes) -> _Checked:
    try:
        doc = orjson.loads(raw)
    except orjson.JSONDecodeError:
        raise bad_request(
            "The model must be this service's JSON export (GET model); the body is not JSON. "
            "Vowpal Wabbit model files from Azure Personalizer cannot be imported.",
            "model",
        ) from None
    if not isinstance(doc, dict) or doc.get("format") != FORMAT:
        raise bad_request(f'The model must be a JSON object with "format": "{FORMAT}" (GET model).', "format")
    if doc.get("formatVersion") != FORMAT_VERSION:
        raise bad_request(f"Only formatVersion {FORMAT_VERSION} can be imported.", "formatVersion")
    settings, theta = doc.get("settings"), doc.get("theta")
    if not isinstance(settings, dict):
        raise bad_request("settings must be an object.", "settings")
    if not isinstance(theta, dict):
        raise bad_request("theta must be an object with dimension, indices and values.", "theta")
    bits = settings.get("bits")
    if isinstance(bits, bool) or not isinstance(bits, int) or not MIN_BITS <= bits <= MAX_BITS:
        raise bad_request(f"settings.bits must be an integer from {MIN_BITS} to {MAX_BITS}.", "settings.bits")
    interactions = settings.get("interactions")
    if not isinstance(interactions, list) or not all(
        isinstance(p, list) and len(p) == 2 and all(isinstance(n, str) and n for n in p) for p in interactions
    ):
        raise bad_request(
            "settings.interactions must be a list of [context namespace, action namespace] pairs.",
            "settings.interactions",
        )
    objective, baseline = settings.get("objective"), settings.get("baseline")
    if objective not in OBJECTIVES:
        raise bad_request(f"settings.objective must be one of {list(OBJECTIVES)}.", "settings.objective")
    if baseline not in BASELINES:
        raise bad_request(f"settings.baseline must be one of {list(BASELINES)}.", "settings.baseline")
    dimension = 1 << bits
    if theta.get("dimension") != dimension:
        raise bad_request(
            f"theta.dimension must be 2^bits = {dimension}, not {theta.get('dimension')!r}.",
            "theta.dimension",
        )
    indices, values = theta.get("indices"), theta.get("values")
    if not isinstance(indices, list) or not isinstance(values, list) or len(indices) != len(values):
        raise bad_request("theta.indices and theta.values must be lists of the same length.", "theta")
    if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < dimension for i in indices):
        raise bad_request(f"theta.indices must be integers from 0 to {dimension - 1}.", "theta.indices")
    if len(set(indices)) != len(indices):
        raise bad_request("theta.indices must not repeat.", "theta.indices")
    dense = np.zeros(dimension)
    dense[np.asarray(indices, dtype=np.int64)] = [_number(v, "theta.values") for v in values]
    learner = _learner(settings.get("learner"))
    return _Checked(
        learner=learner,
        learner_state=_learner_state(doc.get("learnerState"), dimension),
        bits=bits,
        interactions=[[str(c), str(a)] for c, a in interactions],
        learning_rate=_number(settings.get("learningRate"), "settings.learningRate", positive=True),
        objective=objective,
        baseline=baseline,
        baseline_rate=_number(settings.get("baselineRate"), "settings.baselineRate", positive=True),
        baseline_value=_number(doc.get("baselineValue"), "baselineValue"),
        theta=dense,
    )


def _learner(value: Any) -> LearnerSettings:
    if value is None:
        return ARTICLE  # an export from before learners: its theta was learned by the article's rule
    try:
        return LearnerSpec.model_validate(value).settings()
    except ValidationError as exc:
        raise bad_request(
            f"settings.learner is not a learner: {exc.errors()[0]['msg']}.", "settings.learner"
        ) from None


def _learner_state(value: Any, dimension: int) -> LearnerState | None:
    if value is None:
        return None
    if not isinstance(value, dict):
        raise bad_request("learnerState must be an object or null.", "learnerState")
    indices: Any = value.get("indices")
    scale: Any = value.get("scale")
    g2: Any = value.get("g2")
    if not all(isinstance(v, list) for v in (indices, scale, g2)) or not len(indices) == len(scale) == len(
        g2
    ):
        raise bad_request(
            "learnerState.indices, scale and g2 must be lists of the same length.", "learnerState"
        )
    if not all(isinstance(i, int) and not isinstance(i, bool) and 0 <= i < dimension for i in indices):
        raise bad_request(
            f"learnerState.indices must be integers from 0 to {dimension - 1}.", "learnerState.indices"
        )
    if len(set(indices)) != len(indices):
        raise bad_request("learnerState.indices must not repeat.", "learnerState.indices")
    state = LearnerState.zeros(dimension)
    where = np.asarray(indices, dtype=np.int64)
    state.scale[where] = [_number(v, "learnerState.scale") for v in scale]
    state.g2[where] = [_number(v, "learnerState.g2") for v in g2]
    state.norm_sum = _number(value.get("normSum"), "learnerState.normSum")
    state.count = _number(value.get("count"), "learnerState.count")
    state.baseline = _number(value.get("baseline", 0.0), "learnerState.baseline")
    try:
        state.check(dimension)
    except ValueError as exc:
        raise bad_request(f"learnerState: {exc}.", "learnerState") from None
    return state
