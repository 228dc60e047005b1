"""What other features use of safe rollout beside its `service` and `schemas`: the audit log's
table and its reads, and the challengers' maths (the off-policy weight and update order, the scores
and their confidence sequences), for a champion that is not a /v1 policy: a Personalizer loop
(service/personalizer/rollout.py, challengers.py and safe_rollout.py), whose events and challengers
share the rollout's tables (migration 0026), whose rollout settings are `loop_rollouts` (0027), and
whose guard and score history are the policies' code (guard.py, score_history.py)."""

from service.rollout.guard import arm, disarm, watch
from service.rollout.log import apply_settings, events_of, latest_event, range_holding, scale_of, widen
from service.rollout.models import MAX_CHALLENGERS, Challenger, LoopRollout, RolloutEvent
from service.rollout.offpolicy import observe, weight_of
from service.rollout.score_history import ScoreRecorder, ScoreSchedule, rows_of, segments
from service.rollout.scoring import Scale, Scoreboard

__all__ = [
    "MAX_CHALLENGERS", "Challenger", "LoopRollout", "RolloutEvent", "Scale", "ScoreRecorder", "ScoreSchedule",
    "Scoreboard", "apply_settings", "arm", "disarm", "events_of", "latest_event", "observe", "range_holding",
    "rows_of", "scale_of", "segments", "watch", "weight_of", "widen",
]  # fmt: skip
