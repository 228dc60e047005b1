"""The garbage collector is tuned by `pgs serve`'s app factory, in the API process, not by create_app."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# In a fresh interpreter (the tuning is process-wide): the GC's first threshold and frozen objects
# after a create_app() app has started, then after serve_app()'s has.
PROBE = """
import gc, json
from fastapi.testclient import TestClient
from service.app import create_app
from service.cli import serve_app
from service.gc_tuning import YOUNG_THRESHOLD

seen = []
for factory in (create_app, serve_app):
    with TestClient(factory()):
        seen.append([gc.get_threshold()[0], gc.get_freeze_count()])
print(json.dumps({"young_threshold": YOUNG_THRESHOLD, "seen": seen}))
"""


@pytest.mark.slow  # a real server or process
def test_only_the_serving_factory_tunes_the_collector_once_the_app_has_started(tmp_path: Path) -> None:
    env = {**os.environ, "PGS_DATABASE_URL": f"sqlite:///{tmp_path / 'gc.db'}", "PYTHONPATH": str(ROOT)}
    done = subprocess.run(
        [sys.executable, "-c", PROBE], env=env, cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.splitlines()[-1])
    (plain_threshold, plain_frozen), (served_threshold, served_frozen) = out["seen"]
    assert plain_threshold == 700 and plain_frozen == 0  # CPython's defaults
    assert served_threshold == out["young_threshold"] and served_frozen > 0
