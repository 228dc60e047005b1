"""Runs N worker processes and stops them: `pgs worker --concurrency N` and `pgs serve --workers N`.

Children are started with `spawn`, so each builds its own engine (a forked engine would share
its parent's sockets); the tasks' functions reach them by name (pickled), so each child imports
the package that supplied them. A child exits by itself if its parent disappears. Stopping sends each
child SIGTERM (it hands its job back and exits within its grace period), then SIGKILL.
"""

from __future__ import annotations

import logging
import multiprocessing
import os
import signal
import time
from collections.abc import Mapping
from multiprocessing.process import BaseProcess
from types import FrameType
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from service.queue.worker import Chore, Task

log = logging.getLogger("service.supervisor")


def worker_main(index: int, tasks: Mapping[str, Task], chores: tuple[Chore, ...], burst: bool) -> None:
    """A child: settings from the environment, the worker loop running `tasks` and `chores`."""
    from service.process import configure_logging, load_settings
    from service.queue.worker import Worker

    settings = load_settings()
    configure_logging(settings)
    Worker(settings, tasks, chores=chores, exit_with_parent=True).run(burst=burst)


class Supervisor:
    def __init__(
        self, count: int, tasks: Mapping[str, Task], *, chores: tuple[Chore, ...] = (), burst: bool = False
    ) -> None:
        self.count = count
        self.tasks = tasks
        self.chores = chores
        self.burst = burst
        self.processes: list[BaseProcess] = []

    def start(self) -> Supervisor:
        ctx = multiprocessing.get_context("spawn")
        for i in range(self.count):
            proc = ctx.Process(
                target=worker_main,
                args=(i, self.tasks, self.chores, self.burst),
                name=f"pgs-worker-{i}",
                daemon=False,
            )
            proc.start()
            self.processes.append(proc)
        log.info("started %d worker processes: %s", self.count, [p.pid for p in self.processes])
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """SIGTERM every child, wait up to `timeout`, SIGKILL what is left."""
        for proc in self.processes:
            if proc.is_alive() and proc.pid is not None:
                os.kill(proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + timeout
        for proc in self.processes:
            proc.join(max(0.0, deadline - time.monotonic()))
        for proc in self.processes:
            if proc.is_alive():
                proc.kill()
                proc.join()

    def kill(self) -> None:
        for proc in self.processes:
            if proc.is_alive():
                proc.kill()
        for proc in self.processes:
            proc.join()

    def wait(self) -> None:
        """Until every child has exited; SIGTERM/SIGINT stop them, a second signal kills them."""
        signals = 0

        def on_signal(signum: int, _frame: FrameType | None) -> None:
            nonlocal signals
            signals += 1
            for proc in self.processes:
                if proc.is_alive() and proc.pid is not None:
                    os.kill(proc.pid, signal.SIGKILL if signals > 1 else signal.SIGTERM)

        signal.signal(signal.SIGTERM, on_signal)
        signal.signal(signal.SIGINT, on_signal)
        for proc in self.processes:
            proc.join()
