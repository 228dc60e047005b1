"""The client's models are the server's schema: regenerated from the running code, they are the file
that ships; and the client has a method for every operation, the same in `Client` and `AsyncClient`."""

from __future__ import annotations

import importlib.util
import inspect
import re
import sys
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest

from pgs_client import AsyncClient, Client, models
from service.app import create_app
from service.config import Settings

ROOT = Path(__file__).resolve().parents[2]
GENERATOR = ROOT / "clients" / "python" / "generate_models.py"


def generator() -> ModuleType:
    spec = importlib.util.spec_from_file_location("generate_models", GENERATOR)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules.setdefault("generate_models", module)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def schema(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Any]:
    folder = tmp_path_factory.mktemp("schema")
    openapi: dict[str, Any] = create_app(Settings(database_url=f"sqlite:///{folder}/x.db")).openapi()
    return openapi


def test_the_client_models_are_generated_from_the_servers_current_schema(schema: dict[str, Any]) -> None:
    shipped = Path(models.__file__).read_text()
    assert generator().render(schema) == shipped, (
        "pgs_client/models.py differs from the server's schema: run "
        "`python clients/python/generate_models.py` and review the diff"
    )


def test_a_changed_server_schema_changes_the_generated_models(schema: dict[str, Any]) -> None:
    """The comparison above is not vacuous: a field the server adds, drops or retypes shows."""
    render = generator().render
    base = render(schema)
    added = {**schema, "components": {"schemas": {**schema["components"]["schemas"]}}}
    reward_in = added["components"]["schemas"]["RewardIn"]
    added["components"]["schemas"]["RewardIn"] = {
        **reward_in, "properties": {**reward_in["properties"], "weight": {"type": "number"}}
    }  # fmt: skip
    assert "    weight: float | None = None" in render(added) and render(added) != base
    retyped = {**schema, "components": {"schemas": {**schema["components"]["schemas"]}}}
    retyped["components"]["schemas"]["RewardIn"] = {
        **reward_in, "properties": {"reward": {"type": "integer"}}
    }  # fmt: skip
    assert "    reward: int" in render(retyped)


def test_every_component_of_the_schema_is_a_model_of_the_client(schema: dict[str, Any]) -> None:
    for name, component in schema["components"]["schemas"].items():
        generic = re.match(r"^(\w+)\[(\w+)\]$", component.get("title", ""))
        cls = getattr(models, generic.group(1) if generic else name)
        if "enum" in component:
            assert [m.value for m in cls] == component["enum"], name
            continue
        fields = {f.alias or n: f for n, f in cls.model_fields.items()}
        assert set(fields) == set(component.get("properties", {})), name
        required = {alias for alias, f in fields.items() if f.is_required()}
        assert required == set(component.get("required", [])), name
        forbid = component.get("additionalProperties") is False
        assert (cls.model_config.get("extra") == "forbid") == forbid, name


def test_request_bodies_refuse_unknown_fields_and_responses_ignore_them() -> None:
    with pytest.raises(ValueError, match="rewrd"):
        models.RewardIn.model_validate({"rewrd": 1.0})
    out = models.RewardOut.model_validate(
        {"decision_id": "d", "policy_id": "p", "reward": 1.0, "policy_version": 1, "added_later": True}
    )
    assert out.policy_version == 1


def operation_ids(schema: dict[str, Any]) -> list[str]:
    return [op["operationId"] for ops in schema["paths"].values() for op in ops.values()]


def test_the_client_has_a_method_for_every_operation_of_the_api(schema: dict[str, Any]) -> None:
    missing = [op for op in operation_ids(schema) if not callable(getattr(Client, op.split("-", 1)[1], None))]
    assert not missing, f"operations without a Client method: {missing}"


def public_methods(cls: type) -> dict[str, inspect.Signature]:
    return {
        name: inspect.signature(member)
        for name, member in inspect.getmembers(cls, inspect.isfunction)
        if not name.startswith("_") and name != "close"
    }


def test_the_async_client_has_the_same_methods_with_the_same_parameters() -> None:
    sync, async_ = public_methods(Client), public_methods(AsyncClient)
    assert set(sync) == set(async_)
    for name, signature in sync.items():
        assert list(signature.parameters.values()) == list(async_[name].parameters.values()), name
        awaited = async_[name].return_annotation
        if name == "job_events":
            assert (signature.return_annotation, awaited) == ("Iterator[JobEvent]", "AsyncIterator[JobEvent]")
        else:
            assert awaited == signature.return_annotation, name
            assert inspect.iscoroutinefunction(getattr(AsyncClient, name)), name
