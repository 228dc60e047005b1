"""A policy's arrays stored by output above one page (service/policies/domain.py, by_output)

theta, the reward model's W and the normalised learner's scales and accumulators of a policy with
more than 512 parameters are stored with each action's weights together (theta transposed, in C
order), so that a reward of the recommended learner, which moves the taken action's weights,
rewrites the pages of that column only. The rows of smaller policies stay as they are. The same
arrays kept by safe rollout (a challenger's theta and state, a promotion's previous ones) have
their policy's shape and are reordered with it. Nothing else changes; downgrade puts C order back.

Revision ID: 0024
Revises: 0023
Create Date: 2026-12-24 23:40:00
"""

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import sqlalchemy as sa
from alembic import op

revision: str = "0024"
down_revision: str | None = "0023"
branch_labels: str | Sequence[str] | None = None
depends_on: str | Sequence[str] | None = None

PAGE_NUMBERS = 512  # frozen here: a migration must not change when the code does
Reorder = Callable[[bytes, int, int], bytes]


def _to_output(blob: bytes, rows: int, columns: int) -> bytes:
    """(rows x columns) in C order -> by column."""
    return np.frombuffer(blob, dtype="<f8").reshape(rows, columns).T.tobytes()


def _to_c(blob: bytes, rows: int, columns: int) -> bytes:
    """By column -> (rows x columns) in C order."""
    return np.frombuffer(blob, dtype="<f8").reshape(columns, rows).T.tobytes()


def _theta(reorder: Reorder, blob: Any, f: int, o: int) -> bytes | None:
    return None if blob is None else reorder(bytes(blob), f, o)


def _state(reorder: Reorder, blob: Any, f: int, o: int) -> bytes | None:
    """[N, t, b], then the scales and the accumulators, each an array of theta's shape."""
    if blob is None:
        return None
    data, n = bytes(blob), f * o
    head, scale, g2 = data[:24], data[24 : 24 + 8 * n], data[24 + 8 * n :]
    return head + reorder(scale, f, o) + reorder(g2, f, o)


def _shapes(conn: sa.Connection) -> dict[str, tuple[int, int]]:
    """(n_features, n_outputs) of every policy larger than a page."""
    policies = sa.table("policies", sa.column("id"), sa.column("n_features"), sa.column("heads", sa.JSON()))
    out = {}
    for policy_id, n_features, heads in conn.execute(
        sa.select(policies.c.id, policies.c.n_features, policies.c.heads)
    ):
        n_outputs = sum(len(h["actions"]) for h in heads)
        if n_features * n_outputs > PAGE_NUMBERS:
            out[policy_id] = (n_features, n_outputs)
    return out


def _reorder(reorder: Reorder) -> None:
    conn = op.get_bind()
    shapes = _shapes(conn)
    # (table, its key, the column naming the policy, theta-shaped columns, learner-state columns)
    tables = (
        ("policies", "id", "id", ("theta", "reward_model_weights"), ("learner_state",)),
        ("challengers", "id", "policy_id", ("theta",), ("learner_state",)),
        ("rollout_events", "id", "policy_id", ("previous_theta",), ("previous_learner_state",)),
    )
    for name, key, owner, thetas, states in tables:
        columns = (*thetas, *states)
        table = sa.table(
            name, sa.column(key), sa.column(owner), *(sa.column(c, sa.LargeBinary()) for c in columns)
        )
        ids = conn.execute(sa.select(table.c[key], table.c[owner])).all()
        for row_id, policy_id in ids:
            shape = shapes.get(policy_id)
            if shape is None:
                continue
            row = conn.execute(sa.select(*(table.c[c] for c in columns)).where(table.c[key] == row_id)).one()
            values = {c: _theta(reorder, v, *shape) for c, v in zip(thetas, row[: len(thetas)], strict=True)}
            values |= {c: _state(reorder, v, *shape) for c, v in zip(states, row[len(thetas) :], strict=True)}
            conn.execute(table.update().where(table.c[key] == row_id).values(values))


def upgrade() -> None:
    _reorder(_to_output)


def downgrade() -> None:
    _reorder(_to_c)
