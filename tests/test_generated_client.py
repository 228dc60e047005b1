"""A client generated from the service's OpenAPI schema (openapi-python-client) works against a real
server: its method names come from the operation ids, and errors parse as the typed Problem."""

from __future__ import annotations

import importlib
import json
import shutil
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from service.app import create_app
from service.config import Settings
from tests.conftest import Server

pytestmark = pytest.mark.slow  # a code generator and a real server


@pytest.fixture(scope="module")
def generated(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """The package `pgs_generated`, generated from the schema into a folder put on sys.path."""
    folder = tmp_path_factory.mktemp("generated")
    schema = folder / "openapi.json"
    schema.write_text(json.dumps(create_app(Settings(database_url=f"sqlite:///{folder}/x.db")).openapi()))
    tool = shutil.which("openapi-python-client", path=str(Path(sys.executable).parent))
    assert tool is not None, "openapi-python-client (a dev dependency) is not installed"
    done = subprocess.run(
        [tool, "generate", "--path", str(schema), "--meta", "none", "--output-path",
         str(folder / "pgs_generated")],
        capture_output=True, text=True, timeout=120, cwd=folder,
    )  # fmt: skip
    assert (folder / "pgs_generated" / "client.py").exists(), done.stdout + done.stderr
    sys.path.insert(0, str(folder))
    try:
        yield "pgs_generated"
    finally:
        sys.path.remove(str(folder))
        for name in [m for m in sys.modules if m == "pgs_generated" or m.startswith("pgs_generated.")]:
            del sys.modules[name]


def _module(package: str, name: str) -> ModuleType:
    return importlib.import_module(f"{package}.{name}")


def test_the_generated_client_runs_the_online_loop_and_reads_problems(generated: str, server: Server) -> None:
    client: Any = _module(generated, "client").Client(base_url=server.url)
    models: Any = _module(generated, "models")
    create_policy: Any = _module(generated, "api.policies.policies_create_policy")
    create_decision: Any = _module(generated, "api.policies.policies_create_decision")
    reward_decision: Any = _module(generated, "api.policies.policies_reward_decision")

    template = models.PolicyCreateTemplateType0.HELLO_WORLD
    policy = create_policy.sync(client=client, body=models.PolicyCreate(template=template))
    assert isinstance(policy, models.PolicyOut) and policy.version == 0
    one, two = models.DecisionCreate(state=[1.0]), models.DecisionCreate(state=[1.0, 2.0])
    decision = create_decision.sync(client=client, policy_id=policy.id, body=one)
    assert isinstance(decision, models.DecisionOut) and decision.heads[0].label in ("left", "middle", "right")
    reward = reward_decision.sync(client=client, decision_id=decision.id, body=models.RewardIn(reward=1.0))
    assert isinstance(reward, models.RewardOut) and reward.policy_version == 1

    again = reward_decision.sync(client=client, decision_id=decision.id, body=models.RewardIn(reward=1.0))
    assert isinstance(again, models.Problem) and again.status == 409 and "already rewarded" in again.detail
    bad = create_decision.sync(client=client, policy_id=policy.id, body=two)
    assert isinstance(bad, models.Problem) and bad.status == 422
    assert [e.type_ for e in bad.errors] == ["state_length"]
