"""A worker whose task always raises: `python -m tests.queue.failing_worker` (for the retry tests)."""

from __future__ import annotations

from service.jobs.repository import release_policy
from service.process import configure_logging, load_settings
from service.queue.worker import Execution, Task, Worker


def always_fail(execution: Execution) -> None:
    raise RuntimeError(f"injected failure on attempt {execution.lease.attempt}")


if __name__ == "__main__":
    settings = load_settings()
    configure_logging(settings)
    Worker(settings, {"training": Task(run=always_fail, on_end=release_policy)}).run()
