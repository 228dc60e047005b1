"""The tasks of `pgs worker` and `pgs serve`'s workers, by the task name of their jobs.

The queue knows no tasks; this module is where the packages that queue jobs meet: training
(service/jobs/task.py), offline evaluation (service/evaluation/task.py) and Personalizer's
offline evaluation (service/personalizer/evaluations.py). Module-level functions, so a supervisor
can pickle the tasks for the processes it spawns.
"""

from __future__ import annotations

from service.evaluation.task import EVALUATION, EVALUATION_TASK
from service.jobs.task import TRAINING, TRAINING_TASK
from service.personalizer.evaluations import PERSONALIZER_EVALUATION, PERSONALIZER_EVALUATION_TASK
from service.queue.worker import Task

WORKER_TASKS: dict[str, Task] = {
    TRAINING_TASK: TRAINING,
    EVALUATION_TASK: EVALUATION,
    PERSONALIZER_EVALUATION_TASK: PERSONALIZER_EVALUATION,
}
"""What `pgs worker` runs: training and both APIs' evaluation jobs."""
