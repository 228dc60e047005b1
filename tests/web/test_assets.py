"""The dashboard's files, without a browser: served at / and /static/web, every file the page
names exists, and nothing points outside the service."""

from __future__ import annotations

import re
from pathlib import Path

from fastapi.testclient import TestClient

from service.app import create_app
from service.config import Settings
from service.web import STATIC

EXTERNAL = re.compile(r"""(?:https?:)?//[a-z0-9.-]+\.[a-z]{2,}""", re.IGNORECASE)
SVG_NAMESPACE = "http://www.w3.org/2000/svg"


def client(tmp_path: Path) -> TestClient:
    return TestClient(create_app(Settings(database_url=f"sqlite:///{tmp_path}/web.db", auth="disabled")))


def test_root_serves_the_page_with_a_same_origin_content_security_policy(tmp_path: Path) -> None:
    r = client(tmp_path).get("/")
    assert r.status_code == 200 and r.headers["content-type"] == "text/html; charset=utf-8"
    csp = r.headers["content-security-policy"]
    assert "default-src 'self'" in csp and "connect-src 'self'" in csp and "'unsafe-inline'" not in csp
    assert "<title>Policy Gradient Service</title>" in r.text


def test_every_asset_the_page_and_its_modules_name_is_served(tmp_path: Path) -> None:
    c = client(tmp_path)
    html = c.get("/").text
    pending = re.findall(r"""(?:src|href)=["'](/static/web/[^"']+)["']""", html)
    assert "/static/web/js/main.js" in pending and "/static/web/css/dashboard.css" in pending
    seen: set[str] = set()
    while pending:
        url = pending.pop()
        if url in seen:
            continue
        seen.add(url)
        r = c.get(url)
        assert r.status_code == 200, url
        if url.endswith(".js"):
            assert "javascript" in r.headers["content-type"], url
            base = url.rsplit("/", 1)[0]
            pending += [
                f"{base}/{name}" for name in re.findall(r"""from\s+["']\./([\w.-]+\.js)["']""", r.text)
            ]
    modules = {f"/static/web/js/{p.name}" for p in (STATIC / "js").glob("*.js")}
    assert modules <= seen, f"modules nothing imports: {sorted(modules - seen)}"


def test_no_file_of_the_dashboard_points_outside_the_service() -> None:
    for path in STATIC.rglob("*"):
        if path.is_file():
            text = path.read_text(encoding="utf-8").replace(SVG_NAMESPACE, "")
            assert not EXTERNAL.search(text), f"{path.relative_to(STATIC)}: {EXTERNAL.search(text)}"


def test_the_page_is_not_part_of_the_api_schema(tmp_path: Path) -> None:
    paths = client(tmp_path).get("/openapi.json").json()["paths"]
    assert "/" not in paths and not any(p.startswith("/static") for p in paths)
