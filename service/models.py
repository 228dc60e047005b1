"""Every table, imported in one place so that Alembic and the tests see the whole schema."""

from service.db import Base
from service.policies.models import Decision, Policy

__all__ = ["Base", "Decision", "Policy"]
