"""The conditional contextual bandit (Vowpal Wabbit's ``--ccb_explore_adf``) on a loop's policy.

Slots are filled in the request's order. Slot ``j`` is ranked as a single-slot request whose
context is the event's context, that context again crossed with the slot's id (`slot_context`:
VW's CCB appends the slot to every interaction, so a preference may depend on the user and the
slot together), the slot's own features and the slot's id (the feature ``id=<slot id>`` of the
namespace ``_slot``), over the actions that are neither excluded for it nor taken by
a slot before it: its scores ``z_a = theta . phi(context_j, a)``, the softmax over those actions,
the loop's exploration floor shared among them, and a draw of its own from the eventId
(`slot_key`), as single-slot rank draws from the eventId. The slot's namespace is always crossed
with every action namespace (``("_slot", "*")`` is added to the loop's interactions), so that an
action can be preferred in one slot and not in another; the slot's features are crossed as the
loop's interactions say of context namespaces. A slot whose actions are all taken or excluded is
left empty (VW's CCB does the same). Apprentice and LoggingOnly serve each slot's
`baselineAction` with probability 1 (the reference requires them unique, so none is taken twice).

What a slot keeps for learning and evaluation: the action chosen, the probability it was served
with and the whole distribution it was sampled from, the floor, the actions it was sampled among,
and the policy's own most probable one.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass
from functools import lru_cache
from typing import Any

import numpy as np

from service.personalizer import learning
from service.personalizer.learning import LoopMaths
from service.rl import ranking
from service.rl.hashing import WILDCARD, Featurizer, HashedFeatures, SparseRows, feature_hash, flatten
from service.rl.policy import BoolArray, FloatArray

SLOT_NAMESPACE = "_slot"


@dataclass(frozen=True)
class SlotServed:
    chosen: int | None  # index into the actions; None: the slot was left empty
    probability: float
    min_probability: float
    allowed: list[int]  # the actions it was sampled among
    policy_choice: int | None  # the policy's most probable of those
    probabilities: list[float]  # the distribution it was sampled from, over all the event's actions

    def stored(self) -> dict[str, Any]:
        return {
            "chosen": self.chosen,
            "probability": self.probability,
            "probabilities": self.probabilities,
            "minProbability": self.min_probability,
            "allowed": self.allowed,
            "policyChoice": self.policy_choice,
        }


@dataclass(frozen=True)
class SlotInput:
    """What sampling reads of one slot: its id, hashed features, allowed actions and baseline."""

    id: str
    features: HashedFeatures
    allowed: BoolArray
    baseline: int


def slot_featurizer(maths: LoopMaths) -> Featurizer:
    """The loop's featurizer with the slot's namespace crossed with every action namespace."""
    return _featurizer(maths.bits, maths.interactions)


@lru_cache(maxsize=64)
def _featurizer(bits: int, interactions: tuple[tuple[str, str], ...]) -> Featurizer:
    return Featurizer(bits=bits, interactions=(*interactions, (SLOT_NAMESPACE, WILDCARD)))


def slot_context(context: HashedFeatures, features: HashedFeatures, slot_id: str) -> HashedFeatures:
    """The context slot `slot_id` is ranked in: the event's context features, each of them again
    crossed with the slot's id (in its own namespace, so that every interaction of the loop that
    takes that namespace takes the crossed copy too: VW's CCB appends the slot to each interaction),
    the slot's features, and the slot's id (``_slot: id=<slot id>``)."""
    slot_hash = np.uint64(feature_hash(SLOT_NAMESPACE, f"id={slot_id}"))
    crossed = tuple((h * _MIX) ^ slot_hash for h in context.hashes)
    return HashedFeatures(
        namespaces=(*context.namespaces, *context.namespaces, *features.namespaces, SLOT_NAMESPACE),
        hashes=(*context.hashes, *crossed, *features.hashes, np.array([slot_hash], np.uint64)),
        values=(*context.values, *context.values, *features.values, np.ones(1)),
    )


_MIX = np.uint64(0x9E3779B97F4A7C15)
"""What a context feature's hash is multiplied by before its slot's is mixed in (uint64 products
wrap, which is the intent): an odd constant other than the interactions' FNV prime, so that the
crossed copy of a feature is not an index its interactions already use."""


def slot_key(event_id: str, position: int) -> str:
    """What slot `position`'s draw is made from (learning.event_draw): the eventId and the position."""
    return f"{event_id}\x00slot{position}"


Phi = Callable[[int, int, HashedFeatures], SparseRows]
"""phi(event index, slot position, the slot's context) of the event's actions."""


def serve_slots(
    maths: LoopMaths,
    theta: FloatArray,
    events: Sequence[tuple[str, Sequence[SlotInput], int]],
    contexts: Sequence[HashedFeatures],
    mode: str,
    phi: Phi,
) -> list[list[SlotServed]]:
    """Each event's slots, filled in order. `events`: (eventId, slots, number of actions) each.

    Slot ``j`` of every event is ranked together (learning.serve_scores groups them by shape and
    samples each group with one numpy call), then slot ``j + 1``: a slot's allowed actions depend
    on the slots before it in its own event only."""
    taken = [np.zeros(k, dtype=np.bool_) for _, _, k in events]
    served: list[list[SlotServed]] = [[] for _ in events]
    for position in range(max((len(slots) for _, slots, _ in events), default=0)):
        members, scores, masks, keys = [], [], [], []
        for i, (event_id, slots, _) in enumerate(events):
            if position >= len(slots):
                continue
            slot = slots[position]
            allowed = slot.allowed & ~taken[i]
            if not allowed.any():
                served[i].append(SlotServed(None, 0.0, 0.0, [], None, [0.0] * len(allowed)))
                continue
            members.append(i)
            scores.append(
                ranking.scores(theta, phi(i, position, slot_context(contexts[i], slot.features, slot.id)))
            )
            masks.append(allowed)
            keys.append(slot_key(event_id, position))
        ranked = learning.serve_scores(maths, scores, masks, learning.ONLINE, keys)
        for i, allowed, one in zip(members, masks, ranked, strict=True):
            slot = events[i][1][position]
            if mode == learning.ONLINE:
                chosen, probability, shown = one.chosen, one.probability, one.probabilities.tolist()
            else:  # Apprentice and LoggingOnly: the application's own choice for the slot
                chosen, probability = slot.baseline, 1.0
                shown = [0.0] * len(allowed)
                shown[chosen] = 1.0
            taken[i][chosen] = True
            indices = np.flatnonzero(allowed).tolist()
            floor, policy_choice = one.min_probability, one.policy_choice
            served[i].append(SlotServed(chosen, probability, floor, indices, policy_choice, shown))
    return served


def slot_rows(
    featurizer: Featurizer,
    context: HashedFeatures,
    actions: Sequence[HashedFeatures],
    ids: Sequence[str],
    slot: dict[str, Any],
) -> SparseRows:
    """phi of a logged slot (its `features` and `id` as stored), to learn from or evaluate it."""
    features = HashedFeatures.of(flatten(slot["features"]))
    return featurizer.rows(slot_context(context, features, str(slot["id"])), actions, list(ids))


def allowed_mask(slot: dict[str, Any], k: int) -> BoolArray:
    """The actions a logged slot was sampled among, as a mask over the event's `k` actions."""
    mask = np.zeros(k, dtype=np.bool_)
    mask[np.asarray(slot["allowed"], dtype=np.int64)] = True
    return mask
