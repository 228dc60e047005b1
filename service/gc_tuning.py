"""Garbage-collector settings for a serving process, applied once when its app has started.

Process-wide, so only `pgs serve` applies them: uvicorn builds the app with `service.cli:serve_app`
in each API process (`--api-processes N` runs it in every one), which passes `tune_gc=True` to
`create_app`, whose lifespan calls `tune_for_serving()` after start-up has built its objects.
Tests and other embedders call `create_app()` and keep CPython's defaults.

Profiles of the decision and reward routes showed the cyclic collector at about a tenth of
the API process's time: every full collection walked the million objects that start-up
built (modules, SQLAlchemy mappers, pydantic schemas, routes), 60-100 ms each and a p99
spike every few seconds, and the youngest generation was collected every 700 allocations,
a few times per request. `gc.freeze()` moves what start-up built out of the collector's
sight (it is never garbage), and a larger first threshold collects the young generation
every few requests instead. Reference counting frees everything else as before; only the
frequency of the cycle search changes. Measured with bench/http.py: see docs/benchmarks.md.
"""

from __future__ import annotations

import gc

YOUNG_THRESHOLD = 7000
"""Allocations between collections of the youngest generation (CPython's default: 700)."""
OLDER_THRESHOLDS = (10, 10)
"""Collections of one generation between collections of the next (CPython's default)."""

_tuned = False


def tune_for_serving() -> None:
    """Freeze the objects alive now and set the thresholds; later calls (an app's lifespan
    run again, as tests do) change nothing, so at most one start-up's objects stay frozen."""
    global _tuned
    if _tuned:
        return
    _tuned = True
    gc.collect()
    gc.freeze()
    gc.set_threshold(YOUNG_THRESHOLD, *OLDER_THRESHOLDS)
