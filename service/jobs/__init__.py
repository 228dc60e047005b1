"""Training jobs: a job trains its own policy on a built-in environment, worked by the queue."""
