"""The documentation: /docs and /redoc need no internet, and the Markdown stays true to the code.

The Markdown checks: docs/configuration.md lists every setting with its real default, the README
stays short, relative links point at files (and headings) that exist, and no file of the
repository names a path of a development machine.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings

ROOT = Path(__file__).resolve().parents[1]
MARKDOWN = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
README_MAX_LINES = 250


@pytest.mark.parametrize(
    ("page", "document", "title"),
    [
        ("/docs", "/openapi.json", "Policy Gradient Service"),
        ("/redoc", "/openapi.json", "Policy Gradient Service"),
        ("/personalizer/docs", "/personalizer/openapi.json", "Personalizer"),
        ("/personalizer/redoc", "/personalizer/openapi.json", "Personalizer"),
    ],
)
def test_docs_pages_load_only_local_assets(page: str, document: str, title: str, tmp_path: object) -> None:
    app = create_app(Settings(database_url=f"sqlite:///{tmp_path}/docs.db"))
    client = TestClient(app)
    html = client.get(page).text
    urls = re.findall(r"""(?:src|href|spec-url)=["']([^"']+)["']""", html) + re.findall(
        r"url: ?'([^']+)'", html
    )
    assert urls, html
    for url in urls:
        assert not re.match(r"^(https?:)?//", url), f"{page} loads {url} from the internet"
        assert client.get(url).status_code == 200, url
    assert document in urls, urls  # the page shows its own API's document
    assert client.get(document).json()["info"]["title"] == title


def rendered_default(value: object) -> str:
    """How docs/configuration.md writes a default: as an environment variable would spell it."""
    if isinstance(value, bool):
        return str(value).lower()
    if value is None:
        return "unset"
    return str(value)


def settings_table() -> dict[str, str]:
    """`PGS_NAME -> default` from the rows of the "## Settings" section of docs/configuration.md."""
    text = (ROOT / "docs" / "configuration.md").read_text()
    section = text.split("\n## Settings\n", 1)[1].split("\n## ", 1)[0]
    rows = re.findall(r"^\| `(PGS_[A-Z0-9_]+)` \| `([^`]*)` \|", section, flags=re.MULTILINE)
    assert len(rows) == len(dict(rows)), "a variable is listed twice"
    return dict(rows)


def test_configuration_doc_lists_every_setting_with_its_default() -> None:
    documented = settings_table()
    expected = {
        f"PGS_{name.upper()}": rendered_default(field.get_default(call_default_factory=True))
        for name, field in Settings.model_fields.items()
    }
    assert documented == expected


def test_configuration_defaults_are_what_settings_computes_without_environment(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """The field defaults the table is checked against are the values a bare `Settings()` holds."""
    for name in Settings.model_fields:
        monkeypatch.delenv(f"PGS_{name.upper()}", raising=False)
    settings = Settings()
    assert {
        f"PGS_{name.upper()}": rendered_default(getattr(settings, name)) for name in Settings.model_fields
    } == settings_table()


def test_readme_is_short() -> None:
    lines = (ROOT / "README.md").read_text().count("\n")
    assert lines < README_MAX_LINES, f"README.md has {lines} lines; move reference material to docs/"


def github_anchor(heading: str) -> str:
    """The fragment GitHub gives a Markdown heading: lower case, punctuation dropped, spaces to '-'."""
    return re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-")


def anchors_of(path: Path) -> set[str]:
    text = re.sub(r"^```.*?^```", "", path.read_text(), flags=re.MULTILINE | re.DOTALL)
    return {github_anchor(h) for h in re.findall(r"^#+ (.+)$", text, flags=re.MULTILINE)}


@pytest.mark.parametrize("document", MARKDOWN, ids=lambda p: str(p.relative_to(ROOT)))
def test_relative_links_point_at_existing_files_and_headings(document: Path) -> None:
    text = re.sub(r"^```.*?^```", "", document.read_text(), flags=re.MULTILINE | re.DOTALL)
    broken = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path_part, _, fragment = target.partition("#")
        linked = (document.parent / path_part).resolve() if path_part else document
        if not linked.exists():
            broken.append(f"{target}: no such file")
        elif fragment and linked.suffix == ".md" and fragment not in anchors_of(linked):
            broken.append(f"{target}: no such heading")
    assert not broken, f"{document.relative_to(ROOT)}: {broken}"


# Built from pieces, so that this file does not flag itself.
MACHINE_PATHS = ["/" + part + "/" for part in ("work", "home", "Users", "root")]


def test_no_development_machine_path_in_the_repository() -> None:
    if not (ROOT / ".git").exists():
        pytest.skip("not a git checkout: the tracked files are unknown")
    files = subprocess.run(
        ["git", "ls-files", "-z"], cwd=ROOT, check=True, capture_output=True, text=True
    ).stdout.split("\0")
    found = []
    for name in filter(None, files):
        path = ROOT / name
        if not path.is_file():  # deleted in the work tree, not yet committed
            continue
        text = path.read_bytes().decode("utf-8", errors="replace")
        for number, line in enumerate(text.splitlines(), start=1):
            found += [f"{name}:{number}: {p}" for p in MACHINE_PATHS if p in line]
    assert not found, "paths of a development machine:\n" + "\n".join(found)
