"""Personalizer's multi-slot API (v1.1-preview.1 and 2022-09-01-preview) as Vowpal Wabbit's
conditional contextual bandit: several slots of a page filled by one rank, on the same loops.

* `requests.py`: the request's rules (Personalizer's codes), checked and hashed before any write;
* `sampling.py`: the slots filled in order, each from the actions not yet taken nor excluded for it,
  with its features and its id crossed in (pure numpy);
* `ranks.py`: a batch of multi-slot ranks computed from one committed theta and logged by one
  INSERT, through the writer's group commit;
* `events.py`: per-slot rewards, activation and the default reward, each slot learned once;
* `schemas.py`, `routes.py`: the bodies and the routes of both shapes;
* `offline.py`: offline evaluation of multi-slot logs (the first slot, and every slot).
"""
