"""The policy page's safe rollout (rollout.js), in a real browser against a real service whose worker
scores the challengers: the chart has the API's challengers and points over the policy's versions,
marks the automatic promotion and the guard's rollback, the table and the audit log are the API's,
and new scores show up while the page is open."""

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

# Hello World with a champion stuck at 0.3 on the rewarded middle action (tests/rollout/helpers.py).
STUCK = {"template": "hello_world", "name": "stuck", "theta": [[0.0, -0.15, 0.0]], "learning_rate": 1e-9}


@pytest.fixture(scope="module")
def scored(tmp_path_factory: pytest.TempPathFactory, sqlite_template: Path) -> Iterator[Server]:
    """`pgs serve` with a worker recording a challenger's scores every 20 events."""
    path = tmp_path_factory.mktemp("web-rollout") / "pgs.db"
    shutil.copy(sqlite_template, path)
    env = {**FAST_QUEUE_ENV, "PGS_AUTH": "disabled", "PGS_ROLLOUT_SCORE_EVERY": "20"}
    server = Server(f"sqlite:///{path}", env=env).start()
    try:
        yield server
    finally:
        server.stop()


def api(url: str, method: str, path: str, body: Any = None) -> Any:
    r = httpx.request(method, f"{url}{path}", json=body, timeout=10)
    assert r.is_success, r.text
    return r.json()


def play(url: str, policy: str, n: int, reward: float | None = None) -> None:
    """n sampled decisions, each rewarded on its own: +1 for the middle action, else -1 (or `reward`)."""
    made = api(url, "POST", f"/v1/policies/{policy}/decisions/batch", {"states": [[1.0]] * n})["decisions"]
    for d in made:
        r = reward if reward is not None else (1.0 if d["heads"][0]["index"] == 1 else -1.0)
        api(url, "POST", f"/v1/decisions/{d['id']}/reward", {"reward": r})


def caught_up(url: str, policy: str, challenger: str) -> bool:
    """The worker's chore has read every reward: the challenger learned from every decision."""
    decisions = api(url, "GET", f"/v1/policies/{policy}/rewards")["count"]
    return bool(api(url, "GET", f"/v1/policies/{policy}/challengers/{challenger}")["learned"] == decisions)


def history(url: str, policy: str) -> list[dict[str, Any]]:
    items: list[dict[str, Any]] = api(url, "GET", f"/v1/policies/{policy}/history")["items"]
    return items


def total_points(url: str, policy: str) -> int:
    scores = api(url, "GET", f"/v1/policies/{policy}/score-history")
    return sum(len(item["points"]) for item in scores["items"])


def test_the_chart_shows_challengers_over_time_with_the_promotion_and_the_rollback(
    open_dashboard: Callable[[str], Dashboard], scored: Server
) -> None:
    url = scored.url
    policy = api(url, "POST", "/v1/policies", STUCK)["id"]
    api(url, "PATCH", f"/v1/policies/{policy}/safe-rollout",
        {"reward_range": [-1, 1], "rollback_guard": {"window": 100}})  # fmt: skip
    vw = api(url, "POST", f"/v1/policies/{policy}/challengers",
             {"name": "vw zeros", "start": "zeros", "auto_promote": True})  # fmt: skip
    pg = api(url, "POST", f"/v1/policies/{policy}/challengers",
             {"name": "pg", "learner": {"kind": "policy_gradient"}})  # fmt: skip
    played = 0
    while not history(url, policy):  # the chore promotes "vw zeros" by itself once its bound allows
        assert played < 2000, "no automatic promotion after 2,000 events"
        play(url, policy, 20)
        played += 20
        wait_until(lambda: caught_up(url, policy, pg["id"]), "the chore reads the rewards")
    while len(history(url, policy)) < 2:  # every reward -1: the guard rolls the champion back
        assert played < 4000, "the guard did not roll back"
        play(url, policy, 20, reward=-1.0)
        played += 20
        wait_until(lambda: caught_up(url, policy, pg["id"]), "the chore reads the rewards")
    play(url, policy, 60)
    wait_until(lambda: caught_up(url, policy, pg["id"]), "the chore reads the rewards")
    rollback, promotion = history(url, policy)
    assert (promotion["kind"], promotion["trigger"]) == ("promotion", "auto")
    assert promotion["challenger_id"] == vw["id"]
    assert (rollback["kind"], rollback["trigger"]) == ("rollback", "guard")
    scores = api(url, "GET", f"/v1/policies/{policy}/score-history")
    points = sum(len(item["points"]) for item in scores["items"])
    assert [item["name"] for item in scores["items"]] == ["vw zeros", "pg"]
    assert {p["segment"] for p in scores["items"][1]["points"]} == {0, 1, 2}  # afresh at each change

    board = open_dashboard(url).open(f"#policy={policy}")
    page = board.page
    plot = page.locator("#rollout-plot")
    expect(plot).to_have_attribute("data-points", str(points))
    expect(plot).to_have_attribute("data-series", "2")
    expect(plot).to_have_attribute("data-promotions", "1")
    expect(plot).to_have_attribute("data-rollbacks", "1")
    expect(page.locator("#rollout-legend li")).to_have_count(3)  # two challengers and the champion
    legend = page.locator("#rollout-legend li")
    expect(legend.first).to_contain_text("vw zeros (softmax_regression, promoted)")
    expect(page.locator("#rollout-status")).to_contain_text("1 active challenger, 1 promotion, 1 rollback")
    # The table is GET .../challengers: the one active challenger, its events and intervals.
    current = api(url, "GET", f"/v1/policies/{policy}/challengers")["items"]
    assert [c["id"] for c in current] == [pg["id"]]
    row = page.locator(f'#rollout-rows tr[data-challenger="{pg["id"]}"]')
    expect(row.locator("td").nth(2)).to_have_text(f"{current[0]['estimate']['events']:,}")
    expect(row).to_have_attribute("data-eligible", str(current[0]["eligible"]).lower())
    lo, hi = current[0]["champion"]["lower"], current[0]["champion"]["upper"]
    expect(row.locator("td").nth(4)).to_contain_text(f"[{lo:.3f}, {hi:.3f}]")
    events = page.locator("#rollout-events li")
    expect(events).to_have_count(2)
    expect(events.nth(0)).to_have_attribute("data-trigger", "guard")
    expect(events.nth(0)).to_contain_text("rollback (guard, worker)")
    expect(events.nth(1)).to_contain_text("promotion of vw zeros (auto, worker)")
    versions = f"v{promotion['from_version']:,} \u2192 v{promotion['to_version']:,}"
    expect(events.nth(1)).to_contain_text(versions)
    board.wait_for_canvases_to_fit()
    assert board.canvas_pixels("#rollout-plot")["painted"] > 5000  # bands and lines were drawn
    board.screenshot("rollout", DESKTOP, element=".policy-rollout")

    # New scores show up while the page is open (it refreshes with the policy's page).
    play(url, policy, 40)
    wait_until(lambda: caught_up(url, policy, pg["id"]), "the chore reads the rewards")
    more = total_points(url, policy)
    assert more > points
    expect(plot).to_have_attribute("data-points", str(more))


def test_a_policy_without_challengers_says_how_to_add_one(
    open_dashboard: Callable[[str], Dashboard], scored: Server
) -> None:
    policy = api(scored.url, "POST", "/v1/policies", STUCK)["id"]
    page = open_dashboard(scored.url).open(f"#policy={policy}").page
    status = page.locator("#rollout-status")
    expect(status).to_contain_text("No challengers: POST /v1/policies/{id}/challengers")
    expect(page.locator("#rollout-body")).to_be_hidden()
