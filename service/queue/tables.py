"""The Core tables the queue's statements are written against."""

from __future__ import annotations

from typing import cast

from sqlalchemy import Table

from service.queue.models import Job, JobExecution, WorkerRecord

jobs = cast(Table, Job.__table__)
executions = cast(Table, JobExecution.__table__)
workers = cast(Table, WorkerRecord.__table__)
