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


READERS = ("sports", "news", "food")
ARTICLES = ("basketball", "election", "recipe", "gadget", "travel", "movies")
SLOTS = ("hero", "side", "foot")
# Hidden from the loop: each reader's best article per slot. No slot and no reader has one best
# article for all of them (hero's is sports' basketball but news' election...), so it takes the
# reader and the slot together: the slot crossed into the interactions.
BEST = {
    "sports": ("basketball", "travel", "movies"),
    "news": ("election", "basketball", "gadget"),
    "food": ("recipe", "movies", "travel"),
}
ACTIONS = [{"id": a, "features": [{"topic": a}]} for a in ARTICLES]
BASELINES = ("gadget", "travel", "movies")


def reader_body(reader: str, event_id: str) -> dict[str, object]:
    return {
        "contextFeatures": [{"reader": {"kind": reader}}],
        "actions": ACTIONS,
        "slots": [
            {"id": s, "features": [{"place": {"rank": float(k + 1)}}], "baselineAction": b}
            for k, (s, b) in enumerate(zip(SLOTS, BASELINES, strict=True))
        ],
        "eventId": event_id,
    }
