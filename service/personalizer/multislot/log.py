"""The multi-slot events of an evaluation's window, as offline.py scores them.

The events ranked in ``[start, end)`` whose every slot was learned from by the evaluation's
creation (`applied_at`), oldest first, all of them, read by keyset in chunks (one short
transaction each, only the columns the evaluation reads, as Core rows), calling `between_chunks`
before each (the evaluation's lease and stop checks). Memory holds one chunk.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from datetime import datetime

from sqlalchemy import or_, select
from sqlalchemy.orm import Session, sessionmaker

from service.db import transaction
from service.personalizer.models import PersonalizerSlotEvent
from service.personalizer.multislot.offline import LoggedSlotEvent

CHUNK = 1_000


def window_slot_events(
    sessions: sessionmaker[Session],
    loop_id: str,
    start: datetime,
    end: datetime,
    rewarded_before: datetime,
    *,
    between_chunks: Callable[[], None] = lambda: None,
) -> Iterator[LoggedSlotEvent]:
    e = PersonalizerSlotEvent
    where = [
        e.loop_id == loop_id,
        e.created_at < end,
        e.applied_at.is_not(None),
        e.applied_at <= rewarded_before,
    ]
    columns = (e.created_at, e.context, e.actions, e.slots, e.rewards, e.event_id)
    after: tuple[datetime, str] | None = None
    while True:
        query = select(*columns).where(*where).order_by(e.created_at, e.event_id).limit(CHUNK)
        if after is None:
            query = query.where(e.created_at >= start)
        else:  # the keyset's time the only lower bound on created_at, so that the index range starts
            # there (as the single-slot window's reader: service/personalizer/evaluations.py)
            query = query.where(e.created_at >= after[0], or_(e.created_at > after[0], e.event_id > after[1]))
        between_chunks()
        with transaction(sessions) as session:
            rows = session.connection().execute(query).all()
        for r in rows:
            yield LoggedSlotEvent(
                created_at=r.created_at,
                context=r.context,
                actions=r.actions,
                slots=r.slots,
                rewards=[None if s.get("applied") is None else float(s["applied"]) for s in r.rewards],
            )
        if len(rows) < CHUNK:
            return
        after = (rows[-1].created_at, rows[-1].event_id)
