"""The workers' chore for Personalizer loops: close the reward windows.

Every event activated more than `rewardWaitTime` ago and not learned from yet is learned from now:
with the sum of its rewards (`rewardAggregation: sum`), or with the loop's `defaultReward` when it
got none. Deferred events that were never activated have no window and get nothing. Sweeps of
`default_reward_batch` events, one transaction each, until none is due (service.py says why each
event is learned from exactly once, with several workers and clients racing).
"""

from __future__ import annotations

from sqlalchemy import Engine

from service.config import Settings
from service.personalizer.service import Personalizer


def personalizer_rewards_chore(engine: Engine, settings: Settings) -> int:
    personalizer = Personalizer(engine)
    total = 0
    while (applied := personalizer.apply_due_rewards(limit=settings.default_reward_batch)) > 0:
        total += applied
        if applied < settings.default_reward_batch:
            break
    return total
