"""The lock file: uv.lock agrees with pyproject.toml (and the client's), and every install uses it."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
MAKEFILE = (ROOT / "Makefile").read_text()


def _uv() -> str:
    """The Makefile's pinned uv (`make setup` installs it), else one on PATH."""
    pinned = ROOT / ".venv-uv" / "bin" / "uv"
    found = str(pinned) if pinned.exists() else shutil.which("uv")
    if found is None:
        pytest.fail("uv is not installed: `make setup` installs the pinned one in .venv-uv")
    return found


def test_the_lock_file_agrees_with_pyproject_toml() -> None:
    """A dependency changed in pyproject.toml without `make lock` fails here (and `make` refuses it)."""
    check = subprocess.run(
        [_uv(), "lock", "--check", "--offline"], cwd=ROOT, capture_output=True, text=True, timeout=120
    )
    assert check.returncode == 0, f"uv.lock is stale: run `make lock`\n{check.stderr}"


def test_one_uv_version_everywhere() -> None:
    """The Makefile, the Dockerfile and [tool.uv] required-version name the same uv."""
    version = re.search(r"^UV_VERSION\s*:=\s*(\S+)$", MAKEFILE, re.M)
    assert version is not None
    pyproject = (ROOT / "pyproject.toml").read_text()
    assert f'required-version = "=={version[1]}"' in pyproject
    assert f"uv=={version[1]}" in (ROOT / "Dockerfile").read_text()


def test_every_install_is_the_locked_set() -> None:
    """make (serve, test) syncs with --locked, the image with --frozen; nothing installs unpinned."""
    assert "$(UV) sync --locked" in MAKEFILE
    dockerfile = (ROOT / "Dockerfile").read_text()
    assert "uv sync --frozen --no-dev" in dockerfile
    for text in (MAKEFILE, dockerfile, (ROOT / ".ci" / "run").read_text()):
        for line in text.splitlines():
            if "pip install" in line and "--no-deps" not in line:  # test-oldest's own two, no deps
                assert re.search(r"pip install (--\S+ )*uv==", line), line  # only uv itself, pinned
