"""service.rl is a library on its own: no HTTP or database layer, Gymnasium optional."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[2]

SCRIPT = """
import sys
sys.modules["gymnasium"] = None  # any import of gymnasium now fails
import service.rl as rl
env = rl.PuckWorld()
obs, _ = env.reset(seed=0)
assert env.action_space is None and obs.shape == (4,)
records = list(rl.Trainer(rl.TrainingConfig(epochs=3), seed=0).run())
assert len(records) == 3
banned = [m for m in sys.modules if m.split(".")[0] in ("fastapi", "sqlalchemy", "pydantic", "starlette")]
assert not banned, banned
print("ok")
"""


def test_engine_imports_no_web_or_database_layer_and_works_without_gymnasium() -> None:
    out = subprocess.run([sys.executable, "-c", SCRIPT], cwd=REPO, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "ok"
