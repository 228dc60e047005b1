"""The job queue: a table in the service's database, worked by worker processes.

`models` are its tables (the job, its executions, the workers) and `JobStatus`; `claim` takes the
next job with one statement, `lease` keeps it (every write of a worker is conditional on still
holding its lease), `finish` ends or hands back a job, `retry` decides between another attempt and
failure, `worker` is the loop, `supervisor` runs N, `stats` reads the figures /metrics shows.
It knows nothing of training or policies: the package that queues jobs hands the worker a `Task`
(how a job runs, and what else its end writes).
"""
