"""Offline evaluation of candidate policies on a policy's logged decisions (IPS, SNIPS, DR).

`engine` and `estimators` are the maths (pure numpy and service.rl). The rest is the service
around it: `models` (the table), `log` (reading the decisions in chunks), `service` (create, read,
list, cancel), `task` (what a worker runs), `schemas` and `router` (HTTP), `cli` (`pgs evaluate`).
"""
