"""docker-compose.yml stays valid without Docker: every command is a real `pgs` subcommand
with real options, and every PGS_* variable is a real setting."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import yaml

from service.cli import build_parser
from service.config import Settings

ROOT = Path(__file__).resolve().parent.parent


def _compose() -> dict[str, Any]:
    data: dict[str, Any] = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    return data


def test_every_service_command_parses_as_a_pgs_command() -> None:
    services = _compose()["services"]
    assert {"postgres", "migrate", "api", "worker"} <= set(services)
    for name, service in services.items():
        if name == "postgres":
            continue
        command = service["command"]
        assert command[0] == "pgs", name
        build_parser().parse_args(command[1:])  # exits (fails the test) on an unknown option


def test_every_pgs_variable_is_a_setting_and_valid() -> None:
    known = {f"PGS_{field.upper()}" for field in Settings.model_fields}
    for name, service in _compose()["services"].items():
        env = service.get("environment", {})
        if name == "postgres":
            continue
        assert env, name
        for key in env:
            assert key in known, f"{name}: {key} is not a setting"
        Settings(**{k.removeprefix("PGS_").lower(): v for k, v in env.items()})


def test_services_wait_for_the_database_and_the_migration() -> None:
    services = _compose()["services"]
    assert services["postgres"]["healthcheck"]
    assert services["migrate"]["depends_on"]["postgres"]["condition"] == "service_healthy"
    for name in ("api", "worker"):
        assert services[name]["depends_on"]["migrate"]["condition"] == "service_completed_successfully"
    assert "pgdata" in _compose()["volumes"]


def test_dockerfile_runs_as_a_non_root_user_from_a_slim_base() -> None:
    text = (ROOT / "Dockerfile").read_text()
    assert "FROM python:3.11-slim" in text and "\nUSER pgs" in text


def test_the_compose_deployment_requires_api_keys() -> None:
    services = _compose()["services"]
    for name in ("api", "worker", "migrate"):
        assert services[name]["environment"]["PGS_AUTH"] == "required", name
    assert services["api"]["environment"]["PGS_HOST"] == "0.0.0.0"  # allowed: keys are required
