"""ISO 8601 durations, as Personalizer's `rewardWaitTime` speaks them (``PT10M``, ``P1DT2H``, ``PT0.5S``).

Years and months are refused: their length in seconds depends on the calendar.
"""

from __future__ import annotations

import re

_DURATION = re.compile(
    r"^P(?:(?P<weeks>\d+(?:\.\d+)?)W)?(?:(?P<days>\d+(?:\.\d+)?)D)?"
    r"(?:T(?:(?P<hours>\d+(?:\.\d+)?)H)?(?:(?P<minutes>\d+(?:\.\d+)?)M)?(?:(?P<seconds>\d+(?:\.\d+)?)S)?)?$"
)
_SECONDS = {"weeks": 604800.0, "days": 86400.0, "hours": 3600.0, "minutes": 60.0, "seconds": 1.0}


def parse_duration(text: str) -> float:
    """Seconds in an ISO 8601 duration; ValueError when it is not one (or has years or months)."""
    match = _DURATION.match(text.strip().upper())
    if match is None or text.strip().upper() in ("P", "PT") or text.strip().upper().endswith("T"):
        raise ValueError(
            f"{text!r} is not an ISO 8601 duration such as PT10M (years and months are not allowed)"
        )
    return sum(float(v) * _SECONDS[k] for k, v in match.groupdict().items() if v is not None)


def format_duration(seconds: float) -> str:
    """The shortest ISO 8601 form of `seconds` (``PT10M``, ``P1DT2H``, ``PT0.5S``, ``PT0S``)."""
    days, rest = divmod(seconds, 86400.0)
    hours, rest = divmod(rest, 3600.0)
    minutes, secs = divmod(rest, 60.0)
    date = f"{int(days)}D" if days else ""
    time = "".join(f"{_number(v)}{unit}" for v, unit in ((hours, "H"), (minutes, "M"), (secs, "S")) if v)
    if not date and not time:
        return "PT0S"
    return f"P{date}" + (f"T{time}" if time else "")


def _number(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else f"{value:.6f}".rstrip("0")
