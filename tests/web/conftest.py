"""Fixtures of the dashboard's end-to-end tests: one `pgs serve` (API and a worker) on SQLite,
and Debian's headless Chromium driven by Playwright. The tests test the page, not the backends,
so they run on SQLite only, whatever PGS_TEST_BACKENDS says."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pytest
from playwright.sync_api import (
    Browser,
    BrowserContext,
    ConsoleMessage,
    Page,
    Playwright,
    Request,
    expect,
    sync_playwright,
)

from service.auth.keys import create_key
from service.db import make_engine, make_sessionmaker, transaction
from tests.conftest import FAST_QUEUE_ENV, Server

CHROMIUM = Path("/usr/bin/chromium")
# An assertion waits for what it names (a selector, a text) as long as a page's own actions do:
# Playwright's 5 s default for `expect` failed on a loaded CI machine while Swagger UI rendered.
expect.set_options(timeout=20_000)
SCREENSHOTS = Path(__file__).resolve().parents[2] / "artifacts" / "screenshots"
# No GPU, no sandbox (root in CI), and none of Chromium's own background traffic: with the
# network cut off the tests pass the same.
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-background-networking"]
DESKTOP = {"width": 1280, "height": 900}
PHONE = {"width": 390, "height": 844}


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    """The tests of this folder that launch Chromium (those using the `browser` fixture) are
    `browser` tests: `make test-fast` leaves them out."""
    here = Path(__file__).parent
    for item in items:
        if item.path.is_relative_to(here) and "browser" in getattr(item, "fixturenames", ()):
            item.add_marker(pytest.mark.browser)


@pytest.fixture(scope="module")
def live(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[Server]:
    path = tmp_path_factory.mktemp("web") / "pgs.db"
    shutil.copy(sqlite_template, path)
    server = Server(f"sqlite:///{path}", env={**FAST_QUEUE_ENV, "PGS_AUTH": "disabled"}).start()
    try:
        yield server
    finally:
        server.stop()


@dataclass
class SecuredServer:
    server: Server
    key: str


@pytest.fixture(scope="module")
def secured(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[SecuredServer]:
    """A service with PGS_AUTH=required, and one API key for it."""
    path = tmp_path_factory.mktemp("web-auth") / "pgs.db"
    shutil.copy(sqlite_template, path)
    url = f"sqlite:///{path}"
    engine = make_engine(url)
    with transaction(make_sessionmaker(engine)) as session:
        key = create_key(session, "dashboard test").token
    engine.dispose()
    server = Server(url, env={**FAST_QUEUE_ENV, "PGS_AUTH": "required"}).start()
    try:
        yield SecuredServer(server=server, key=key)
    finally:
        server.stop()


@pytest.fixture(scope="module")
def playwright() -> Iterator[Playwright]:
    with sync_playwright() as p:
        yield p


@pytest.fixture(scope="module")
def browser(playwright: Playwright) -> Iterator[Browser]:
    if not CHROMIUM.exists():
        pytest.skip(f"the dashboard tests need Debian's Chromium at {CHROMIUM} (apt-get install -y chromium)")
    browser = playwright.chromium.launch(executable_path=str(CHROMIUM), args=CHROMIUM_ARGS)
    try:
        yield browser
    finally:
        browser.close()


@dataclass
class Dashboard:
    """A page of the dashboard, with every request it made and every error it logged."""

    page: Page
    url: str
    requests: list[Request] = field(default_factory=list)
    console_errors: list[str] = field(default_factory=list)
    page_errors: list[str] = field(default_factory=list)

    def open(self, fragment: str = "") -> Dashboard:
        self.page.goto(f"{self.url}/{fragment}")
        self.page.wait_for_selector("#jobs-table[data-total]")  # the first API answers are in
        return self

    def external_requests(self) -> list[str]:
        return [r.url for r in self.requests if not r.url.startswith(("http://127.0.0.1:", "data:"))]

    def screenshot(self, name: str, viewport: dict[str, int], element: str | None = None) -> Path:
        """The whole page at this viewport's width, or only `element` (a selector): a phone-width
        page is too tall to read once scaled down, one part of it is not."""
        SCREENSHOTS.mkdir(parents=True, exist_ok=True)
        self.page.set_viewport_size(viewport)
        self.wait_for_canvases_to_fit()
        path = SCREENSHOTS / f"{name}-{viewport['width']}.png"
        if element is None:
            self.page.screenshot(path=str(path), full_page=True)
        else:
            self.page.locator(element).screenshot(path=str(path))
        return path

    def wait_for_canvases_to_fit(self) -> None:
        """Wait until every visible canvas has been redrawn for its box: the page's `fit` (draw.js)
        sizes a canvas's backing store to its CSS box times devicePixelRatio, then draws in the
        same task, so a store that matches the box is a canvas drawn at this size."""
        self.page.wait_for_function(
            """() => [...document.querySelectorAll("canvas")]
                .filter((c) => c.clientWidth > 0 && c.clientHeight > 0)
                .every((c) => {
                    const dpr = window.devicePixelRatio || 1;
                    return c.width === Math.round(Math.round(c.clientWidth) * dpr)
                        && c.height === Math.round(Math.round(c.clientHeight) * dpr);
                })"""
        )

    def canvas_pixels(self, selector: str) -> dict[str, Any]:
        """How many pixels of the canvas are painted, and how many in the accent colour."""
        result: dict[str, Any] = self.page.evaluate(
            """(selector) => {
                const c = document.querySelector(selector);
                const data = c.getContext("2d").getImageData(0, 0, c.width, c.height).data;
                const accent = getComputedStyle(document.documentElement).getPropertyValue("--accent").trim();
                const probe = document.createElement("canvas").getContext("2d");
                probe.fillStyle = accent;
                probe.fillRect(0, 0, 1, 1);
                const [ar, ag, ab] = probe.getImageData(0, 0, 1, 1).data;
                let painted = 0, accented = 0;
                for (let i = 0; i < data.length; i += 4) {
                    if (data[i + 3] === 0) continue;
                    painted += 1;
                    const d = Math.abs(data[i] - ar) + Math.abs(data[i + 1] - ag)
                        + Math.abs(data[i + 2] - ab);
                    if (data[i + 3] > 200 && d < 60) accented += 1;
                }
                return {painted, accented, width: c.width, height: c.height};
            }""",
            selector,
        )
        return result


@pytest.fixture
def open_dashboard(browser: Browser) -> Iterator[Callable[[str], Dashboard]]:
    """Dashboards on a service's URL, each in a fresh browser context (no storage kept); at the
    end, none of them may have reached beyond the service or thrown an uncaught error."""
    opened: list[tuple[BrowserContext, Dashboard]] = []

    def make(url: str) -> Dashboard:
        context = browser.new_context(viewport=DESKTOP, service_workers="block")
        page = context.new_page()
        page.set_default_timeout(20_000)
        board = Dashboard(page=page, url=url)
        page.on("request", lambda request: board.requests.append(request))
        page.on("pageerror", lambda error: board.page_errors.append(str(error)))

        def on_console(message: ConsoleMessage) -> None:
            if message.type == "error":
                board.console_errors.append(message.text)

        page.on("console", on_console)
        opened.append((context, board))
        return board

    yield make
    for context, board in opened:
        context.close()
        assert board.external_requests() == [], "the page reached beyond the service"
        assert board.page_errors == [], "uncaught errors in the page"


@pytest.fixture
def dashboard(open_dashboard: Callable[[str], Dashboard], live: Server) -> Dashboard:
    return open_dashboard(live.url)
