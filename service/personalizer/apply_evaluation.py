"""`POST configurations/applyFromEvaluation` `{evaluationId, policyName}`: one of a completed
evaluation's candidates becomes the loop's learning settings (both API shapes; 204).

What each candidate (service/personalizer/offline.py) gives the loop:
* `Current model`: its settings (bits, interactions, exploration) and its theta, the copy the
  evaluation took at its creation: settings and model both go back to what was scored.
* a `Custom` or `OfflineExperimentation` policy: its settings (bits, interactions, exploration and
  learning rate, VW's `-l` as the evaluation read it) and its name as the policy's. The model is
  not replaced, since an evaluation keeps no weights of the policies it learned: theta starts
  over when bits or interactions change (as a policy PUT does), else it is kept and learns on
  under the new settings.
* `Online policy`: nothing changes (it is the loop's own: Personalizer's `OnlinePolicyRetained`).
* `Baseline` and `Random` are references, not learning settings: 400.
An evaluation that is not completed is a 400; an unknown evaluation 404 `ResourceNotFound`; a
name that is none of its candidates 404 `LearningSettingsNotFound`.
"""

from __future__ import annotations

from typing import Any

import numpy as np
from sqlalchemy import select

from service.db import transaction, utcnow
from service.personalizer import evaluations
from service.personalizer import theta as theta_store
from service.personalizer.errors import PersonalizerError, bad_request
from service.personalizer.evaluation_models import COMPLETED
from service.personalizer.models import PersonalizerLoop
from service.personalizer.offline import CandidateSpec
from service.personalizer.service import Personalizer

SETTINGS_NOT_FOUND = "LearningSettingsNotFound"


def apply_from_evaluation(loops: Personalizer, owner: str, evaluation_id: str, policy_name: str) -> None:
    evaluation = evaluations.get_evaluation(loops, owner, evaluation_id)
    if evaluation.status != COMPLETED:
        raise bad_request(
            f"Evaluation {evaluation_id!r} is {evaluation.status}: only a completed evaluation's "
            "learning settings can be applied.",
            "evaluationId",
        )
    specs = [CandidateSpec.from_json(c) for c in evaluation.request["candidates"]]
    spec = next((s for s in specs if s.name == policy_name), None)
    if spec is None:
        raise PersonalizerError(
            404,
            SETTINGS_NOT_FOUND,
            f"Learning settings {policy_name!r} not found in evaluation {evaluation_id!r}: "
            f"its candidates are {[s.name for s in specs]}.",
        )
    if spec.kind in ("baseline", "uniform"):
        raise bad_request(f"{policy_name!r} is a reference policy, not learning settings.", "policyName")
    if spec.kind == "logging":
        return
    settings = spec.settings
    changes: dict[str, Any] = {
        "bits": int(settings["bits"]),
        "interactions": [[str(c), str(a)] for c, a in settings["interactions"]],
        "exploration_percentage": 100.0 * float(settings["epsilon"]),
    }
    if spec.kind == "learner":
        changes.update(
            learning_rate=float(settings["learning_rate"]), policy_name=spec.name, policy_extra=None
        )
        loops.configure(owner, changes)
        return
    _restore_model(loops, evaluation.loop_id, changes, spec.theta or {"indices": [], "values": []})


def _restore_model(
    loops: Personalizer, loop_id: str, changes: dict[str, Any], weights: dict[str, list[Any]]
) -> None:
    """The settings and theta of the evaluation's copy in one transaction: no rank sees one alone.
    `loop_id` is the evaluation's (the owner's loop, found already): no second read of the loop."""
    theta = np.zeros(1 << changes["bits"])
    theta[np.asarray(weights["indices"], dtype=np.int64)] = np.asarray(weights["values"], dtype=np.float64)
    query = (
        select(PersonalizerLoop)
        .where(PersonalizerLoop.id == loop_id)
        .with_for_update(key_share=True)  # as service.py's configure: the writer's event inserts go on
        .execution_options(populate_existing=True)
    )
    with transaction(loops.sessions) as session:
        loop = session.scalars(query).one()
        for name, value in changes.items():
            setattr(loop, name, value)
        loop.theta = theta_store.encode(theta)
        loop.version += 1
        now = utcnow()
        loop.model_created_at = now
        loop.configured_at = now
    theta_store.CACHE.forget(loop_id)
