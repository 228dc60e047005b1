"""What other features use of safe rollout beside its `service` and `schemas`: the audit log's
table and its reads, and the challengers' maths (the off-policy weight and update order, the scores
and their confidence sequences), for a champion that is not a /v1 policy: a Personalizer loop
(service/personalizer/rollout.py and challengers.py), whose events and challengers share the
rollout's tables (migration 0026)."""

from service.rollout.log import events_of, latest_event, range_holding
from service.rollout.models import MAX_CHALLENGERS, Challenger, RolloutEvent
from service.rollout.offpolicy import observe, weight_of
from service.rollout.scoring import Scale, Scoreboard

__all__ = [
    "MAX_CHALLENGERS", "Challenger", "RolloutEvent", "Scale", "Scoreboard", "events_of", "latest_event",
    "observe", "range_holding", "weight_of",
]  # fmt: skip
