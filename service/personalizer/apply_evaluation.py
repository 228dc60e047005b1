"""`POST configurations/applyFromEvaluation` `{evaluationId, policyName}`: one of a completed
evaluation's candidates becomes the loop's champion (both API shapes; 204), through safe rollout's
install (service/personalizer/rollout.py): one transaction writes the new settings and model as a
new version of the loop and an audit event (`GET history`: who, when, the evaluation, the
candidate's estimates and the online policy's, and the replaced settings and model), which `POST
rollback` undoes.

What each candidate (service/personalizer/offline.py) gives the loop:
* `Current model`: its settings (bits, interactions, exploration) and its theta, the copy the
  evaluation took at its creation: settings and model both go back to what was scored (the
  learner's state too when bits or interactions differ: it would describe other weights).
* a `Custom` or `OfflineExperimentation` policy: its settings (bits, interactions, exploration and
  learning rate, VW's `-l` as the evaluation read it), its name as the policy's, and the model it
  learned while it was scored (the evaluation keeps each learner's final theta and baseline:
  `learned` in its result), with the rule it learned by (the article's, the loop's objective and
  baseline), so the loop goes on from the weights that earned the estimate. An evaluation
  completed before weights were kept has none: the model then starts over when bits or
  interactions change, else it is kept, and learns on under the new settings (as until 2026-12-24).
* `Online policy`: nothing changes, no event (it is the loop's own: Personalizer's
  `OnlinePolicyRetained`).
* `Baseline` and `Random` are references, not learning settings: 400.
An evaluation that is not completed is a 400; an unknown evaluation 404 `ResourceNotFound`; a
name that is none of its candidates 404 `LearningSettingsNotFound`. Each refusal changes nothing.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from service.db import transaction
from service.learners import ARTICLE, settings_to_json
from service.personalizer import evaluations
from service.personalizer import theta as theta_store
from service.personalizer.errors import PersonalizerError, bad_request
from service.personalizer.evaluation_models import COMPLETED, PersonalizerEvaluation
from service.personalizer.models import PersonalizerLoop
from service.personalizer.offline import CandidateSpec
from service.personalizer.rollout import Champion, actor_of, install, locked_loop, locked_rollout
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
    with transaction(loops.sessions) as session:
        rollout = locked_rollout(session, evaluation.loop_id)  # its guard: disarmed (no bound to keep)
        loop = locked_loop(session, evaluation.loop_id)  # the owner's loop, found by get_evaluation
        install(
            session, loop, _champion(loop, spec, evaluation), kind="promotion", trigger="manual",
            actor=actor_of(owner), details=_details(evaluation, spec), rollout=rollout,
        )  # fmt: skip
    theta_store.CACHE.forget(evaluation.loop_id)


def _champion(loop: PersonalizerLoop, spec: CandidateSpec, evaluation: PersonalizerEvaluation) -> Champion:
    """The candidate as the loop's settings and model (the module's docstring says what each gives)."""
    settings = spec.settings
    changes: dict[str, Any] = {
        "bits": int(settings["bits"]),
        "interactions": [[str(c), str(a)] for c, a in settings["interactions"]],
        "exploration_percentage": 100.0 * float(settings["epsilon"]),
    }
    same_features = changes["bits"] == loop.bits and changes["interactions"] == loop.interactions
    if spec.kind == "theta":  # the current model's copy: its theta; the loop's learner goes on
        state = loop.learner_state if same_features else None
        return Champion(changes, _blob(spec.theta, changes["bits"]), state)
    changes.update(learning_rate=float(settings["learning_rate"]), policy_name=spec.name, policy_extra=None)
    learned = ((evaluation.result or {}).get("learned") or {}).get(spec.name)
    if learned is None:  # an evaluation from before weights were kept: the settings alone
        if same_features:
            return Champion(changes, loop.theta, loop.learner_state)
        return Champion({**changes, "baseline_value": 0.0}, theta_store.encode(np.zeros(1)), None)
    changes.update(
        learner=settings_to_json(ARTICLE),  # the rule it learned by (CandidateSpec.maths)
        objective=settings.get("objective", loop.objective),
        baseline_kind=settings.get("baseline_kind", loop.baseline_kind),
        baseline_rate=float(settings.get("baseline_rate", loop.baseline_rate)),
        baseline_value=float(learned["baseline"]),
    )
    return Champion(changes, _blob(learned, changes["bits"]), None)


def _blob(weights: dict[str, list[Any]] | None, bits: int) -> bytes:
    """Sparse weights `{indices, values}` as the loop's theta blob (service/personalizer/theta.py)."""
    theta = np.zeros(1 << bits)
    if weights is not None:
        theta[np.asarray(weights["indices"], dtype=np.int64)] = np.asarray(
            weights["values"], dtype=np.float64
        )
    return theta_store.encode(theta)


def _details(evaluation: PersonalizerEvaluation, spec: CandidateSpec) -> dict[str, Any]:
    """The audit event's: the evaluation, the candidate, and its estimates beside the online policy's."""
    results = {r["name"]: r for r in (evaluation.result or {}).get("policyResults", [])}
    mine, online = results.get(spec.name, {}), results.get("Online policy", {})
    return {
        "source": "applyFromEvaluation",
        "evaluationId": evaluation.evaluation_id,
        "policyName": spec.name,
        "policySource": spec.source,
        "arguments": spec.arguments,
        "events": (evaluation.result or {}).get("events"),
        "estimates": mine.get("estimates"),
        "onlineEstimates": online.get("estimates"),
        "effectiveSampleSize": mine.get("effectiveSampleSize"),
        "learnedWeights": spec.kind == "theta" or "learned" in (evaluation.result or {}),
    }
