"""An evaluation as the 2022-09-01-preview reports it: `EvaluationDetails` (lists) and `Evaluation`
with `content`, each policy's summary and time series over a window the client asks for.

The evaluation stores, per policy, its IPS sums for each day of its window (`summary`, the buckets
of service/personalizer/offline.py, one per day from the evaluation's startTime: `SUMMARY_WINDOW`).
So this shape's series are made of those days: `intervalInMinutes` is 1440 (the default here; the
reference's 5, 60, 360 and 720 are 400: finer buckets are not kept), and the query's
`[startTime, endTime)` selects the days that begin within it. `window`: `Expanding` (the default)
gives each point the estimate over the selected days up to and including its own, `Rolling` the
estimate of its day alone. The reference pairs Expanding with 5 minutes only; with days only, both
are served.

Each estimate is IPS, (sum w r) / n, with the normal approximation's 95% interval,
[mean - h, mean + h], h = 1.96 sqrt((sum (w r)^2 / n - mean^2) / n), the v1.0 summary's
`averageReward` and `confidenceInterval`; both are null where the selected days hold no event. Each
policy also carries `estimates`, this service's IPS, SNIPS and DR with bootstrap intervals over
the evaluation's whole window (the v1.0 body's).
"""

from __future__ import annotations

from datetime import datetime
from typing import Any

import numpy as np

from service.db import as_utc, iso_z
from service.personalizer.errors import bad_request
from service.personalizer.evaluation_models import COMPLETED, FAILED, PersonalizerEvaluation
from service.personalizer.offline import DAY_SUMS, SUMMARY_WINDOW, ips_summary

INTERVAL_MINUTES = int(SUMMARY_WINDOW.total_seconds() // 60)
REFERENCE_INTERVALS = (5, 60, 360, 720, 1440)
WINDOWS = ("Expanding", "Rolling")
STATUS = {COMPLETED: "Succeeded", FAILED: "Failed"}
"""The preview's `EvaluationJobStatus`; a pending evaluation (queued or being computed) is `Running`."""


def details_body(evaluation: PersonalizerEvaluation) -> dict[str, Any]:
    """The preview's `EvaluationDetails` (an item of `GET evaluations`)."""
    return {
        "id": evaluation.evaluation_id,
        "name": evaluation.name,
        "startTime": iso_z(evaluation.start_time),
        "endTime": iso_z(evaluation.end_time),
        "creationTime": iso_z(evaluation.created_at),
        "status": STATUS.get(evaluation.status, "Running"),
        "evaluationType": "Manual",
    }


def check_series_query(
    start: datetime, end: datetime, interval: int | None, window: str | None
) -> tuple[datetime, datetime, str]:
    """The query of `GET evaluations/{id}`, checked: 400 naming the parameter this service cannot serve."""
    start, end = as_utc(start), as_utc(end)
    if start >= end:
        raise bad_request("startTime must be before endTime.", "startTime")
    if interval is not None and interval != INTERVAL_MINUTES:
        allowed = ", ".join(str(m) for m in REFERENCE_INTERVALS)
        raise bad_request(
            f"intervalInMinutes={interval} is not served (the reference's {allowed}): this service keeps an "
            f"evaluation's sums per day, so its series have intervalInMinutes={INTERVAL_MINUTES}.",
            "intervalInMinutes",
        )
    if window is not None and window not in WINDOWS:
        raise bad_request(f"window must be one of {list(WINDOWS)}.", "window")
    return start, end, window or "Expanding"


def evaluation_content_body(
    evaluation: PersonalizerEvaluation, start: datetime, end: datetime, window: str
) -> dict[str, Any]:
    """The preview's `Evaluation`: the details, `optimalPolicy`, `description` and `content`."""
    body = details_body(evaluation)
    result = evaluation.result or {}
    if result.get("optimalPolicy") is not None:
        body["optimalPolicy"] = result["optimalPolicy"]
    if evaluation.error is not None:
        body["description"] = evaluation.error
    body["content"] = {
        "startTime": iso_z(start),
        "endTime": iso_z(end),
        "intervalInMinutes": INTERVAL_MINUTES,
        "value": [_policy_series(p, start, end, window) for p in result.get("policyResults", [])],
    }
    return body


def _policy_series(policy: dict[str, Any], start: datetime, end: datetime, window: str) -> dict[str, Any]:
    days = [
        d for d in policy.get("summary", []) if start <= as_utc(datetime.fromisoformat(d["timeStamp"])) < end
    ]
    data = []
    for i, day in enumerate(days):
        span = days[: i + 1] if window == "Expanding" else [day]
        data.append({"timeStamp": day["timeStamp"], **_estimate(span)})
    return {
        "name": policy["name"],
        "arguments": policy["arguments"],
        "policySource": policy["policySource"],
        "summary": _estimate(days),
        "timeseries": {"data": data},
        "estimates": policy.get("estimates"),
    }


def _estimate(days: list[dict[str, Any]]) -> dict[str, Any]:
    """IPS over `days` and its normal 95% interval, from their sums."""
    sums = np.array([[float(d[k]) for k in DAY_SUMS] for d in days]).reshape(-1, len(DAY_SUMS))
    total = ips_summary(sums.sum(axis=0))
    mean, half = total["averageReward"], total["confidenceInterval"]
    if mean is None or half is None:
        return {"expectedReward": None, "confidenceInterval": None}
    return {"expectedReward": mean, "confidenceInterval": [mean - half, mean + half]}
