"""SQL of the policies domain: the statements of the write path, and the queries of reads."""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, cast

from sqlalchemy import Connection, Table, bindparam, func, select, update
from sqlalchemy.orm import Session

from service.policies.models import Decision, Policy

policies = cast(Table, Policy.__table__)
decisions = cast(Table, Decision.__table__)

_POLICY_COLUMNS = (
    policies.c.id,
    policies.c.version,
    policies.c.state_size,
    policies.c.feature_map,
    policies.c.bias,
    policies.c.n_features,
    policies.c.heads,
    policies.c.learning_rate,
    policies.c.objective,
    policies.c.derivative,
    policies.c.theta,
    policies.c.training_job_id,
)


def load_policy_row(conn: Connection, policy_id: str, *, for_update: bool) -> Any:
    stmt = select(*_POLICY_COLUMNS).where(policies.c.id == policy_id)
    if for_update:
        # NO KEY UPDATE: locks out other updaters but not inserts of decisions that reference the row.
        stmt = stmt.with_for_update(key_share=True) if conn.dialect.name == "postgresql" else stmt
    return conn.execute(stmt).first()


def load_decision_rows(conn: Connection, decision_ids: Sequence[str]) -> list[Any]:
    stmt = (
        select(
            decisions.c.id, decisions.c.policy_id, decisions.c.state, decisions.c.actions, decisions.c.reward
        )
        .where(decisions.c.id.in_(list(decision_ids)))
        .order_by(decisions.c.id)  # a fixed lock order, so two batches never deadlock on decisions
    )
    if conn.dialect.name == "postgresql":
        stmt = stmt.with_for_update()
    return list(conn.execute(stmt))


def write_policies(conn: Connection, rows: list[dict[str, Any]]) -> None:
    if rows:
        conn.execute(
            update(policies)
            .where(policies.c.id == _bind("b_id"))
            .values(theta=_bind("b_theta"), version=_bind("b_version"), updated_at=_bind("b_updated_at")),
            rows,
        )


def insert_decisions(conn: Connection, rows: list[dict[str, Any]]) -> None:
    if rows:
        conn.execute(decisions.insert(), rows)


def mark_rewarded(conn: Connection, rows: list[dict[str, Any]]) -> None:
    if rows:
        conn.execute(
            update(decisions)
            .where(decisions.c.id == _bind("b_id"), decisions.c.reward.is_(None))
            .values(
                reward=_bind("b_reward"),
                rewarded_at=_bind("b_rewarded_at"),
                update_version=_bind("b_update_version"),
            ),
            rows,
        )


def _bind(name: str) -> Any:
    return bindparam(name)


# Reads and CRUD, through the ORM session.


def get_policy(session: Session, policy_id: str) -> Policy | None:
    return session.get(Policy, policy_id)


def list_policies(session: Session, *, limit: int, offset: int) -> tuple[list[Policy], int]:
    total = session.scalar(select(func.count()).select_from(Policy)) or 0
    items = session.scalars(
        select(Policy).order_by(Policy.created_at.desc(), Policy.id).limit(limit).offset(offset)
    ).all()
    return list(items), total


def rewards_in_order(session: Session, policy_id: str) -> list[float]:
    """The rewards a policy received, in the order they were applied."""
    rows = session.execute(
        select(Decision.reward)
        .where(Decision.policy_id == policy_id, Decision.update_version.is_not(None))
        .order_by(Decision.update_version, Decision.rewarded_at, Decision.id)
    ).scalars()
    return [float(r) for r in rows if r is not None]
