"""The job queue: a table in the service's database, worked by worker processes.

`claim` takes the next job with one statement, `lease` keeps it (every write of a worker
is conditional on still holding its lease), `finish` ends or hands back a job, `retry`
decides between another attempt and failure, `worker` is the loop, `supervisor` runs N.
"""
