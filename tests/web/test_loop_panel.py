"""The Personalizer loop's page (loop.js, #loop), in a real browser against a real service whose
worker scores the loop's challengers and runs its guard: the chart has the API's challengers and
points over the loop's log time, marks the promotion and the guard's rollback, and the table, the
settings and the audit log are the API's."""

from __future__ import annotations

import shutil
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest
from playwright.sync_api import expect

from tests.conftest import FAST_QUEUE_ENV, Server
from tests.waiting import wait_until
from tests.web.conftest import DESKTOP, Dashboard

BASE = "/personalizer/v1.0"
ACTIONS = [{"id": i, "features": [{"topic": i}]} for i in ("x", "y", "z")]


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[Server]:
    """`pgs serve` whose worker sweeps every 0.2 s and records a challenger's scores every 10 events."""
    path = tmp_path_factory.mktemp("web-loop") / "pgs.db"
    shutil.copy(sqlite_template, path)
    env = {
        **FAST_QUEUE_ENV, "PGS_AUTH": "disabled", "PGS_ROLLOUT_SCORE_EVERY": "10",
        "PGS_DEFAULT_REWARD_INTERVAL_SECONDS": "0.2",
    }  # fmt: skip
    server = Server(f"sqlite:///{path}", env=env).start()
    try:
        yield server
    finally:
        server.stop()


def api(url: str, method: str, path: str, body: Any = None) -> Any:
    r = httpx.request(method, f"{url}{path}", json=body, timeout=10)
    assert r.is_success, r.text
    return r.json() if r.content else None


def play(url: str, start: int, n: int, reward: float | None = None) -> None:
    """n ranks, each rewarded on its own: `reward`, or 1 for action x and 0 otherwise."""
    for i in range(start, start + n):
        body = {"eventId": f"e{i}", "contextFeatures": [{"user": "u"}], "actions": ACTIONS}
        chosen = api(url, "POST", f"{BASE}/rank", body)["rewardActionId"]
        value = reward if reward is not None else float(chosen == "x")
        api(url, "POST", f"{BASE}/events/e{i}/reward", {"value": value})


def learned(url: str, challenger: str) -> int:
    return int(api(url, "GET", f"{BASE}/challengers/{challenger}")["learned"])


def test_the_loop_page_shows_challengers_over_time_with_the_promotion_and_the_rollback(
    open_dashboard: Callable[[str], Dashboard], scored: Server
) -> None:
    url = scored.url
    api(url, "PATCH", f"{BASE}/safe-rollout", {"rollbackGuard": {"window": 20}})
    fast = api(url, "POST", f"{BASE}/challengers", {"arguments": "--cb_explore_adf -b 12"})  # unnamed
    other = api(url, "POST", f"{BASE}/challengers",
                {"name": "wide", "arguments": "--cb_explore_adf --epsilon 0.5"})  # fmt: skip
    play(url, 0, 40, reward=1.0)
    # The challengers read events applied 5 s ago (SETTLE_SECONDS): wait for the sweep to reach them.
    wait_until(lambda: learned(url, other["id"]) == 40, "the chore reads the events", timeout=60)
    api(url, "POST", f"{BASE}/challengers/{fast['id']}/promote", {"force": True})
    play(url, 40, 20, reward=0.0)
    rolled_back = lambda: len(api(url, "GET", f"{BASE}/history")["value"]) == 2  # noqa: E731
    wait_until(rolled_back, "the guard rolls back", timeout=60)
    play(url, 60, 10)  # scored against the champion put back
    wait_until(lambda: learned(url, other["id"]) == 70, "the chore reads the events", timeout=60)
    rollback, promotion = api(url, "GET", f"{BASE}/history")["value"]
    assert (rollback["kind"], rollback["trigger"], promotion["trigger"]) == ("rollback", "guard", "manual")
    scores = api(url, "GET", f"{BASE}/score-history")
    points = sum(len(item["points"]) for item in scores["value"])
    assert [item["name"] for item in scores["value"]] == [None, "wide"]
    short = fast["id"].split("-")[0]  # how the page names an unnamed challenger
    assert {p["segment"] for p in scores["value"][1]["points"]} == {0, 1, 2}  # afresh at each change

    board = open_dashboard(url).open("#loop")
    page = board.page
    plot = page.locator("#loop-plot")
    expect(plot).to_have_attribute("data-points", str(points))
    expect(plot).to_have_attribute("data-series", "2")
    expect(plot).to_have_attribute("data-promotions", "1")
    expect(plot).to_have_attribute("data-rollbacks", "1")
    legend = page.locator("#loop-legend li")
    expect(legend).to_have_count(3)  # two challengers and the champion
    expect(legend.first).to_contain_text(f"{short} (--cb_explore_adf -b 12, promoted)")
    status = page.locator("#loop-status")
    expect(status).to_contain_text("rollback guard: window 20 at 0.95")
    expect(status).to_contain_text("1 active challenger, 1 promotion, 1 rollback")
    current = api(url, "GET", f"{BASE}/challengers")["value"]
    row = page.locator(f'#loop-rows tr[data-challenger="{other["id"]}"]')
    expect(row.locator("td").nth(1)).to_have_text("--cb_explore_adf --epsilon 0.5")
    expect(row.locator("td").nth(2)).to_have_text(f"{current[0]['estimate']['events']:,}")
    events = page.locator("#loop-events li")
    expect(events).to_have_count(2)
    expect(events.nth(0)).to_contain_text("rollback (guard, worker)")
    expect(events.nth(0)).to_contain_text("window upper")
    expect(events.nth(1)).to_contain_text(f"promotion of {short} (manual, anonymous)")
    expect(events.nth(1)).to_contain_text("forced")
    board.wait_for_canvases_to_fit()
    assert board.canvas_pixels("#loop-plot")["painted"] > 5000  # bands and lines were drawn
    board.screenshot("loop-rollout", DESKTOP, element="#loop")

    page.locator("#loop-close").click()
    expect(page.locator("#loop")).to_be_hidden()


def test_a_loop_without_challengers_says_how_to_add_one(dashboard: Dashboard) -> None:
    page = dashboard.open().page
    page.locator('nav.links a[href="#loop"]').click()
    status = page.locator("#loop-status")
    expect(status).to_contain_text("No challengers: POST /personalizer/v1.0/challengers")
    expect(status).to_contain_text(
        "Rule lower_vs_upper, confidence 0.95, reward range [0, 1], no rollback guard"
    )
    expect(page.locator("#loop-body")).to_be_hidden()
