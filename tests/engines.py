"""One engine per database URL for the tests' own reads and writes beside the app.

Helpers such as `snapshot` (every row of every table, before and after a refused request) and
fixtures such as Personalizer's `loops` used to build an engine per call and dispose of it: on
PostgreSQL that is a new server connection each time (a backend process forked, authenticated and
set up: about 4.5 ms of the test's CPU and 25 ms of wall time here), and SQLAlchemy's statement
cache, which lives in the engine, started empty each time. make-test-fast's set built about 1,750
engines and opened about 900 PostgreSQL connections that way.

`engine_for(url)` keeps the engines of the last few URLs: a worker's PostgreSQL database is one URL
for the whole session, and the shared apps' SQLite file (tests/conftest.py) another; a test's own
SQLite file is a URL of its own, and falls out of the cache, disposed, as newer ones come in.
An engine is service.db's (`make_engine`: SQLite's BEGIN IMMEDIATE, WAL and busy timeout, as the
service writes) or, with `plain=True`, SQLAlchemy's own (`create_engine`: a reader that takes no
write lock), as each caller built before; both pre-ping on PostgreSQL, so a connection closed under
them is replaced rather than met. A test that listens to an engine's events, or must see a
connection of its own, builds its own engine.
"""

from __future__ import annotations

import atexit
import threading
from collections import OrderedDict

from sqlalchemy import Engine, create_engine

from service.db import make_engine

KEEP = 8  # engines: the two backends' databases, both kinds, and a few tests' own SQLite files

_engines: OrderedDict[tuple[str, bool], Engine] = OrderedDict()
_lock = threading.Lock()  # tests start threads (racing workers) that may call in at once


def engine_for(url: str, *, plain: bool = False) -> Engine:
    """The kept engine of `url`, built on first use (do not dispose of it: the cache does)."""
    key = (url, plain)
    with _lock:
        engine = _engines.get(key)
        if engine is None:
            engine = _engines[key] = create_engine(url, pool_pre_ping=True) if plain else make_engine(url)
        _engines.move_to_end(key)
        while len(_engines) > KEEP:
            _engines.popitem(last=False)[1].dispose()
        return engine


@atexit.register
def _dispose_all() -> None:
    with _lock:
        while _engines:
            _engines.popitem()[1].dispose()
