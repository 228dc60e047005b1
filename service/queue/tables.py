"""The Core tables the queue's statements are written against."""

from __future__ import annotations

from typing import cast

from sqlalchemy import Table

from service.jobs.models import Job, JobExecution
from service.policies.models import Policy

jobs = cast(Table, Job.__table__)
executions = cast(Table, JobExecution.__table__)
policies = cast(Table, Policy.__table__)
