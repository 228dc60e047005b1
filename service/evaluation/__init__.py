"""Offline evaluation of candidate policies on the logged decisions (IPS, SNIPS, doubly robust).

``service.evaluation.engine`` is the pure maths (numpy + service.rl; no database, no HTTP): the
surface (queue task, routes, CLI, dashboard) imports only that module. docs/evaluation.md has the
formulas.
"""
