"""What other features use of safe rollout beside its `service` and `schemas`: the audit log's
table and its reads, for a champion that is not a /v1 policy (a Personalizer loop:
service/personalizer/rollout.py writes its events into the same log, migration 0026)."""

from service.rollout.log import events_of, latest_event
from service.rollout.models import RolloutEvent

__all__ = ["RolloutEvent", "events_of", "latest_event"]
