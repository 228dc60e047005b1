"""What the multi-slot tests share: bodies, the two shapes' paths, reading the logged events."""

from __future__ import annotations

from typing import Any

from sqlalchemy import func, select

from service.personalizer.models import PersonalizerSlotEvent
from service.personalizer.service import Personalizer

V11 = "/personalizer/v1.1-preview.1"
PREVIEW = "/personalizer"
Q = "?api-version=2022-09-01-preview"
SHAPES = [(V11, ""), (PREVIEW, Q)]


def slot_actions(*ids: str) -> list[dict[str, Any]]:
    return [{"id": i, "features": [{"topic": i}, {"size": {"n": float(k + 1)}}]} for k, i in enumerate(ids)]


def slot_body(**extra: Any) -> dict[str, Any]:
    """Three slots over five actions; each slot's baseline its own."""
    return {
        "contextFeatures": [{"user": {"type": "a"}}],
        "actions": slot_actions("a", "b", "c", "d", "e"),
        "slots": [
            {"id": "hero", "features": [{"size": "large"}], "baselineAction": "a"},
            {"id": "side", "features": [{"size": "small"}], "excludedActions": ["a"], "baselineAction": "b"},
            {"id": "foot", "features": [{"size": "tiny"}], "baselineAction": "c"},
        ],
        **extra,
    }


def slot_events(loops: Personalizer) -> dict[str, PersonalizerSlotEvent]:
    with loops.sessions() as session:
        return {e.event_id: e for e in session.scalars(select(PersonalizerSlotEvent))}


def slot_event_count(loops: Personalizer) -> int:
    with loops.sessions() as session:
        return int(session.scalar(select(func.count()).select_from(PersonalizerSlotEvent)) or 0)
