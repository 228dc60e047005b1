"""Server-sent events of a job (`GET /v1/jobs/{id}/events`), read line by line.

The stream sends `event: progress` whenever the job changes and `event: end` once it has ended,
then closes; each event's data is the job. A stream whose API key is revoked sends `event:
unauthorized` with a 401 problem and closes: that becomes the `Unauthorized` error, as a new
request with that key would get.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import httpx

from pgs_client.errors import Unauthorized
from pgs_client.models import JobOut, Problem


@dataclass(frozen=True)
class JobEvent:
    event: Literal["progress", "end"]
    job: JobOut


class EventParser:
    """Feed it the stream's lines; it returns an event at each blank line that ends one."""

    def __init__(self, response: httpx.Response) -> None:
        self.response = response
        self.event = "message"
        self.data: list[str] = []

    def feed(self, line: str) -> JobEvent | None:
        if line.startswith(":"):
            return None  # a comment: the keep-alive
        if line:
            name, _, value = line.partition(":")
            value = value.removeprefix(" ")
            if name == "event":
                self.event = value
            elif name == "data":
                self.data.append(value)
            return None
        event, data = self.event, "\n".join(self.data)
        self.event, self.data = "message", []
        if not data:
            return None
        if event == "unauthorized":
            raise Unauthorized(self.response, Problem.model_validate_json(data))
        if event == "progress":
            return JobEvent("progress", JobOut.model_validate_json(data))
        if event == "end":
            return JobEvent("end", JobOut.model_validate_json(data))
        return None  # an event this client does not know yet
