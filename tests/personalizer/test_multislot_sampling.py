"""The conditional contextual bandit's sampling order: no action in two slots, and each event's
slots drawn with the probabilities of filling them in order, against a direct computation."""

from __future__ import annotations

import itertools
import math
import uuid
from collections import Counter

import numpy as np
import pytest
from sqlalchemy import update

from service.personalizer import theta as theta_store
from service.personalizer.models import PersonalizerLoop
from service.personalizer.multislot import requests, sampling
from service.personalizer.multislot.ranks import write_slot_ranks
from service.personalizer.service import Personalizer, maths_of
from service.rl.hashing import HashedFeatures, flatten
from service.writes.transactions import WriterConnection
from tests.personalizer.multislot_helpers import slot_actions, slot_events

EVENTS = 6000
IDS = ("a", "b", "c", "d")
SLOTS = [
    requests.SlotRequest("hero", [{"size": "large"}], [], "a"),
    requests.SlotRequest("side", [{"size": "small"}], ["a"], "b"),
    requests.SlotRequest("foot", [], [], "c"),
]
CONTEXT = [{"user": {"type": "reader", "age": 0.7}}]


def _chi2_critical(df: int, z: float = 3.09) -> float:
    """The chi-square quantile at p = 0.001 (z = 3.09), by Wilson and Hilferty's approximation."""
    return df * (1 - 2 / (9 * df) + z * math.sqrt(2 / (9 * df))) ** 3


def _direct(theta: np.ndarray, loops: Personalizer) -> dict[tuple[str, ...], float]:
    """P(slot 1 gets a1, slot 2 a2, slot 3 a3) = prod_j p_j(a_j), each p_j the softmax of slot j's
    scores over the actions neither excluded for it nor taken before, mixed with the uniform by the
    exploration floor: computed here from the scores alone, by enumeration."""
    with loops.sessions() as session:
        loop = session.query(PersonalizerLoop).one()
        maths = maths_of(loop)
        eps = loop.exploration_percentage / 100
    featurizer = sampling.slot_featurizer(maths)
    actions = slot_actions(*IDS)
    context = HashedFeatures.of(flatten(CONTEXT))
    hashed = [HashedFeatures.of(flatten(a["features"])) for a in actions]
    contexts = [sampling.slot_context(context, HashedFeatures.of(flatten(s.features)), s.id) for s in SLOTS]
    scores = [featurizer.rows(c, hashed, list(IDS)).dense(theta.shape[0]) @ theta for c in contexts]
    out = {}
    for order in itertools.permutations(range(len(IDS)), len(SLOTS)):
        p, taken = 1.0, set()
        for j, (slot, a) in enumerate(zip(SLOTS, order, strict=True)):
            allowed = [k for k in range(len(IDS)) if IDS[k] not in slot.excluded and k not in taken]
            if a not in allowed:
                p = 0.0
                break
            z = np.array([scores[j][k] for k in allowed])
            soft = np.exp(z - z.max()) / np.exp(z - z.max()).sum()
            p *= (1 - eps) * soft[allowed.index(a)] + eps / len(allowed)
            taken.add(a)
        if p > 0:
            out[tuple(IDS[k] for k in order)] = p
    return out


@pytest.mark.slow  # a chi-squared test over thousands of ranks: about 3 s
def test_the_slots_are_sampled_in_order_without_repeating_an_action(loops: Personalizer) -> None:
    loops.ensure_loop("")
    rng = np.random.default_rng(7)
    with loops.sessions.begin() as session:
        dimension = 1 << session.query(PersonalizerLoop).one().bits
        theta = rng.normal(0, 0.3, dimension)  # every weight: the slots' distributions are far from uniform
        session.execute(
            update(PersonalizerLoop).values(
                theta=theta_store.encode(theta), version=PersonalizerLoop.version + 1
            )
        )
    prepared = [
        requests.prepare(
            "", requests.MultiSlotRequest(CONTEXT, slot_actions(*IDS), SLOTS, uuid.uuid4().hex, False)
        )
        for _ in range(EVENTS)
    ]
    connection = WriterConnection(loops.engine)
    try:
        with connection.transaction() as sql:
            written = write_slot_ranks(prepared, sql)  # the writer's batch: one theta, one INSERT
    finally:
        connection.close()
    assert all(w.error is None for w in written)
    seen = Counter()
    for w in written:
        assert w.result is not None
        chosen = tuple(s["rewardActionId"] for s in w.result.slots)
        assert len(set(chosen)) == len(chosen)  # no action in two slots
        assert chosen[1] != "a"  # nor in a slot that excludes it
        seen[chosen] += 1
    expected = _direct(theta, loops)
    assert set(seen) <= set(expected)
    assert abs(sum(expected.values()) - 1) < 1e-9
    chi2 = sum((seen[cell] - EVENTS * p) ** 2 / (EVENTS * p) for cell, p in expected.items())
    assert chi2 < _chi2_critical(len(expected) - 1), chi2
    # the probabilities logged per slot are those of the direct computation's factors
    events = slot_events(loops)
    some = events[prepared[0].event_id]
    served = tuple(some.actions[s["chosen"]]["id"] for s in some.slots)
    assert math.prod(s["probability"] for s in some.slots) == pytest.approx(expected[served], rel=1e-9)
    assert max(expected.values()) > 5 * min(expected.values())  # a test of the order, not of uniformity
