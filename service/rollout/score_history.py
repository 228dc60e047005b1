"""The challengers' scores over time: a row per challenger every so many events (or seconds), written
by the rollout chore in the transaction that scored them, bounded per challenger, kept for a while.

Each row holds both sides of one challenger's scoreboard at one point of the log: the challenger's
estimate and interval, and its champion's over the same decisions (what the promotion rule compares).
There is no separate champion series: the champion is scored only beside a challenger, over that
challenger's decisions, and two challengers started at different times score it over different ones.

* **Where on the log.** `log_version` is the reward log's `update_version` of the last reward the
  board had read: the policy's version after that reward. It is the x-axis every challenger and every
  promotion or rollback share (an event's `from_version`), whatever the clock of the worker was.
* **When.** After each decision that brings the board `every` events past the challenger's last row
  (so a backlog read in one batch still gives a row per `every` events, each at its place on the
  log), and at the end of a batch when the last row is `seconds` old and there are new events (a
  slow policy still gets a row now and then). A board started afresh (a promotion, a rollback, a new
  reward range or confidence, an imported theta) starts a new `segment`: a new key, kept beside the
  board in the challenger's `score` (a board found fresh at a batch's start is a new segment).
* **Bounded.** When a challenger has more than `points` rows, every second one is deleted (its first
  and newest are kept): the whole span stays, at half the resolution where it was thinned, and the
  older parts end up sparser than the newer ones (each thinning halves what is there then).
* **Retention.** Rows older than `PGS_ROLLOUT_SCORE_RETENTION_DAYS` are deleted by the retention chore;
  a challenger's rows go with it (and with its policy), by the foreign key.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from datetime import datetime, timedelta
from typing import Any

from sqlalchemy import Float, ForeignKey, Index, Integer, String, delete, func, select
from sqlalchemy.orm import Mapped, Session, mapped_column

from service.db import Base, UTCDateTime, new_id, take, utcnow
from service.rollout.models import Challenger
from service.rollout.scoring import Scale, Scoreboard


class ChallengerScore(Base):
    """One point of a challenger's scoreboard: both sides' estimate, interval and sample size."""

    __tablename__ = "challenger_scores"

    id: Mapped[str] = mapped_column(String(36), primary_key=True, default=new_id)
    challenger_id: Mapped[str] = mapped_column(ForeignKey("challengers.id", ondelete="CASCADE"))
    # The row's number among its challenger's: their order (several can share a log_version, since a
    # batch of rewards is one update of the policy, one version).
    seq: Mapped[int] = mapped_column(Integer)
    log_version: Mapped[int] = mapped_column(Integer)  # the reward log's update_version: see the module
    # A loop's point: the applied_at of the last event it read (None: a policy's; migration 0027).
    log_time: Mapped[datetime | None] = mapped_column(UTCDateTime())
    segment: Mapped[str] = mapped_column(String(36))  # the board's key: a new one when it starts afresh
    events: Mapped[int] = mapped_column(Integer)
    estimate: Mapped[float | None] = mapped_column(Float)
    lower: Mapped[float] = mapped_column(Float)
    upper: Mapped[float] = mapped_column(Float)
    effective_sample_size: Mapped[float] = mapped_column(Float)
    champion_estimate: Mapped[float | None] = mapped_column(Float)
    champion_lower: Mapped[float] = mapped_column(Float)
    champion_upper: Mapped[float] = mapped_column(Float)
    recorded_at: Mapped[datetime] = mapped_column(UTCDateTime(), default=utcnow)

    __table_args__ = (
        Index("ix_challenger_scores_challenger_id_seq", "challenger_id", "seq"),
        Index("ix_challenger_scores_recorded_at", "recorded_at"),
    )


@dataclass(frozen=True)
class ScoreSchedule:
    """When the chore records a row (service/config.py's `rollout_score_*` settings)."""

    every: int = 50
    seconds: float = 60.0
    points: int = 500


@dataclass
class ScoreRecorder:
    """One challenger's rows during one batch of the chore: `observe` after each decision it scored,
    `close` after the batch. Reads the challenger's newest row once, at the start."""

    session: Session
    challenger: Challenger
    basis: str
    scale: Scale
    schedule: ScoreSchedule
    last_events: int = 0
    last_at: datetime | None = None
    added: int = 0
    segment: str = ""
    seq: int = 0
    _log_version: int | None = field(default=None, repr=False)
    _log_time: datetime | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        stored = self.challenger.score or {}
        if stored.get("basis") == self.basis and stored.get("segment"):
            self.segment = stored["segment"]
        else:  # the board starts afresh in this batch (service/rollout/promotion.py's board_of)
            self.segment = new_id()
        row = self.session.execute(
            select(
                ChallengerScore.segment,
                ChallengerScore.seq,
                ChallengerScore.events,
                ChallengerScore.recorded_at,
            )
            .where(ChallengerScore.challenger_id == self.challenger.id)
            .order_by(ChallengerScore.seq.desc())
            .limit(1)
        ).first()
        self.seq = 0 if row is None else row.seq
        if row is not None and row.segment == self.segment:
            self.last_events, self.last_at = row.events, row.recorded_at

    def observe(self, board: Scoreboard, log_version: int | None, log_time: datetime | None = None) -> None:
        """After a decision scored: `log_version` its place on a policy's log; a loop's is `log_time`
        (the event's applied_at), its `log_version` the loop's version then."""
        self._log_version, self._log_time = log_version, log_time
        if board.events - self.last_events >= self.schedule.every:
            self._record(board)

    def close(self, board: Scoreboard) -> None:
        """After the batch's board is stored (store_board replaces `score`): keep the segment's key."""
        self.challenger.score = {**(self.challenger.score or {}), "segment": self.segment}
        stale = self.last_at is None or utcnow() - self.last_at >= timedelta(seconds=self.schedule.seconds)
        if board.events > self.last_events and stale:
            self._record(board)
        if self.added:
            thin(self.session, self.challenger.id, self.schedule.points)

    def _record(self, board: Scoreboard) -> None:
        mine, theirs = board.challenger_summary(self.scale), board.champion_summary(self.scale)
        now = utcnow()
        self.session.add(
            ChallengerScore(
                challenger_id=self.challenger.id,
                seq=self.seq + 1,
                log_version=self._log_version or 0,
                log_time=self._log_time,
                segment=self.segment,
                events=board.events,
                estimate=mine["estimate"],
                lower=mine["lower"],
                upper=mine["upper"],
                effective_sample_size=mine["effective_sample_size"],
                champion_estimate=theirs["estimate"],
                champion_lower=theirs["lower"],
                champion_upper=theirs["upper"],
                recorded_at=now,
            )
        )
        self.last_events, self.last_at = board.events, now
        self.added += 1
        self.seq += 1


def thin(session: Session, challenger_id: str, points: int) -> int:
    """Past `points` rows, delete every second one (the first and the newest kept), again until at most
    `points` are left; how many went."""
    session.flush()
    count = session.scalar(
        select(func.count())
        .select_from(ChallengerScore)
        .where(ChallengerScore.challenger_id == challenger_id)
    )
    if (count or 0) <= points:
        return 0
    ids = list(
        session.scalars(
            select(ChallengerScore.id)
            .where(ChallengerScore.challenger_id == challenger_id)
            .order_by(ChallengerScore.seq)
        )
    )
    kept = ids
    while len(kept) > points:  # more than once only after a batch that recorded more than `points`
        kept = kept[0::2] if len(kept) % 2 else [*kept[0:-1:2], kept[-1]]
    doomed = sorted(set(ids) - set(kept))
    for start in range(0, len(doomed), 500):  # bound the statement's parameters
        session.execute(delete(ChallengerScore).where(ChallengerScore.id.in_(doomed[start : start + 500])))
    return len(doomed)


def prune_score_history(session: Session, batch: int, *, retention_days: float) -> int:
    """The retention chore's sweep: at most `batch` rows recorded more than `retention_days` ago."""
    cutoff = utcnow() - timedelta(days=retention_days)
    ids = session.scalars(
        take(
            session,
            select(ChallengerScore.id)
            .where(ChallengerScore.recorded_at < cutoff)
            .order_by(ChallengerScore.recorded_at, ChallengerScore.id)
            .limit(batch),
        )
    ).all()
    if ids:
        session.execute(delete(ChallengerScore).where(ChallengerScore.id.in_(list(ids))))
    return len(ids)


def rows_of(session: Session, challenger_ids: list[str]) -> dict[str, list[ChallengerScore]]:
    """Each challenger's rows, in the log's order."""
    out: dict[str, list[ChallengerScore]] = {cid: [] for cid in challenger_ids}
    if not challenger_ids:
        return out
    for row in session.scalars(
        select(ChallengerScore)
        .where(ChallengerScore.challenger_id.in_(challenger_ids))
        .order_by(ChallengerScore.challenger_id, ChallengerScore.seq)
    ):
        out[row.challenger_id].append(row)
    return out


def segments(rows: list[ChallengerScore]) -> list[int]:
    """Each row's segment number: 0 for the first board, + 1 each time a board started afresh."""
    out: list[int] = []
    for i, row in enumerate(rows):
        out.append(0 if i == 0 else out[-1] + (row.segment != rows[i - 1].segment))
    return out


def point_json(row: ChallengerScore, segment: int) -> dict[str, Any]:
    return {
        "log_version": row.log_version, "segment": segment, "recorded_at": row.recorded_at,
        "estimate": {
            "estimate": row.estimate, "lower": row.lower, "upper": row.upper,
            "effective_sample_size": row.effective_sample_size, "events": row.events,
        },
        "champion": {
            "estimate": row.champion_estimate, "lower": row.champion_lower, "upper": row.champion_upper,
            "effective_sample_size": float(row.events), "events": row.events,
        },
    }  # fmt: skip
