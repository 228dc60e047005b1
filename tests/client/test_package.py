"""`pgs_client` is a package of its own: it installs with httpx and pydantic alone (gymnasium for
the bridge), and imports none of the server's dependencies."""

from __future__ import annotations

import json
import re
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
CLIENT = ROOT / "clients" / "python"
SERVER_ONLY = ["service", "fastapi", "starlette", "sqlalchemy", "alembic", "psycopg", "orjson", "uvicorn",
               "prometheus_client", "pydantic_settings"]  # fmt: skip

IMPORT = """
import json, sys
BLOCKED = set(sys.argv[1].split(","))
class Block:
    def find_spec(self, name, path=None, target=None):
        if name.split(".")[0] in BLOCKED:
            raise ImportError(f"the client imported {name}")
sys.meta_path.insert(0, Block())
import pgs_client, pgs_client.client, pgs_client.async_client, pgs_client.models
pgs_client.Client("http://127.0.0.1:9").close()
if sys.argv[2] == "gym":
    import pgs_client.gym
print(json.dumps(sorted({m.split(".")[0] for m in sys.modules})))
"""


def imported(blocked: list[str], extra: str) -> set[str]:
    done = subprocess.run(
        [sys.executable, "-c", IMPORT, ",".join(blocked), extra],
        capture_output=True, text=True, timeout=120, cwd=CLIENT, env={"PYTHONPATH": str(CLIENT)},
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    return set(json.loads(done.stdout))


@pytest.mark.slow  # a fresh interpreter
def test_the_client_imports_none_of_the_servers_dependencies() -> None:
    loaded = imported([*SERVER_ONLY, "numpy", "gymnasium"], "core")
    assert {"pgs_client", "httpx", "pydantic"} <= loaded


@pytest.mark.slow  # a fresh interpreter
def test_the_bridge_needs_gymnasium_and_numpy_but_not_the_server() -> None:
    assert {"gymnasium", "numpy"} <= imported(SERVER_ONLY, "gym")


def test_its_distribution_depends_on_httpx_and_pydantic_and_gymnasium_for_the_bridge() -> None:
    project = tomllib.loads((CLIENT / "pyproject.toml").read_text())["project"]

    def names(requirements: list[str]) -> set[str]:
        return {re.split(r"[<>=\[ ;]", r, maxsplit=1)[0] for r in requirements}

    assert names(project["dependencies"]) == {"httpx", "pydantic"}
    assert names(project["optional-dependencies"]["gym"]) == {"gymnasium"}
