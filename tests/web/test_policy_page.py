"""A policy's page in the dashboard (`/#policy=ID`), in a real browser against a real service:
the counts, version and baseline it shows are the API's, its plot has the API's windows, the
probabilities for a typed state are a dry-run decision's, and it keeps up with new rewards."""

from __future__ import annotations

import re
from collections.abc import Callable
from typing import Any

import httpx
from playwright.sync_api import Page, expect

from tests.conftest import Server
from tests.waiting import wait_until
from tests.web.conftest import DESKTOP, PHONE, Dashboard, SecuredServer


def make_policy(url: str, headers: dict[str, str] | None = None, **spec: Any) -> dict[str, Any]:
    r = httpx.post(f"{url}/v1/policies", json=spec, headers=headers)
    assert r.status_code == 201, r.text
    policy: dict[str, Any] = r.json()
    return policy


def reward_decisions(url: str, policy_id: str, *, decisions: int, rewarded: int, state: list[float]) -> None:
    """`decisions` recorded decisions, the first `rewarded` of them rewarded +1 for the last action."""
    for i in range(decisions):
        d = httpx.post(f"{url}/v1/policies/{policy_id}/decisions", json={"state": state}).json()
        if i < rewarded:
            last = len(d["heads"][0]["probabilities"]) - 1
            reward = 1.0 if d["heads"][0]["index"] == last else -1.0
            r = httpx.post(f"{url}/v1/decisions/{d['id']}/reward", json={"reward": reward})
            assert r.status_code == 200, r.text


def dry_run(url: str, policy_id: str, state: list[float]) -> dict[str, Any]:
    r = httpx.post(f"{url}/v1/policies/{policy_id}/decisions", json={"state": state, "record": False})
    assert r.status_code == 201 and r.json()["id"] is None, r.text
    decision: dict[str, Any] = r.json()
    return decision


def dry_run_probabilities(url: str, policy_id: str, state: list[float]) -> list[list[float]]:
    return [head["probabilities"] for head in dry_run(url, policy_id, state)["heads"]]


def fact(page: Page, name: str) -> Any:
    return page.locator(f'#policy-facts [data-fact="{name}"]')


def shown_probabilities(page: Page, head: str) -> list[float]:
    values = page.locator(f'#policy-heads figure[data-head="{head}"] li').evaluate_all(
        "(items) => items.map((li) => li.dataset.probability)"
    )
    return [float(v) for v in values]


def wait_for_state(page: Page, text: str) -> None:
    expect(page.locator("#policy-heads-status")).to_contain_text(f"For {text}: a dry-run decision")


def test_the_page_of_a_policy_shows_its_counts_baseline_plot_and_probabilities(
    dashboard: Dashboard, live: Server
) -> None:
    policy = make_policy(
        live.url,
        template="hello_world",
        name="learning to press right",
        baseline={"kind": "running_mean", "rate": 0.2},
        min_probability=0.05,
    )
    reward_decisions(live.url, policy["id"], decisions=25, rewarded=20, state=[1])
    now = httpx.get(f"{live.url}/v1/policies/{policy['id']}").json()
    history = httpx.get(f"{live.url}/v1/policies/{policy['id']}/rewards", params={"window": 10}).json()
    assert (history["decisions"], history["count"], now["version"]) == (25, 20, 20)

    page = dashboard.open(f"#policy={policy['id']}").page
    expect(page.locator("#policy")).to_be_visible()
    expect(page.locator("#policy-id")).to_have_attribute("title", policy["id"])
    expect(page.locator("#policy-name")).to_contain_text("learning to press right")
    expect(fact(page, "decisions")).to_have_text("25")
    expect(fact(page, "rewards")).to_have_text("20")
    expect(fact(page, "reward-rate")).to_have_text("80%")
    expect(fact(page, "version")).to_have_text("20")
    expect(fact(page, "learning-rate")).to_have_text("0.1")
    expect(fact(page, "objective")).to_contain_text("probability")
    expect(fact(page, "floor")).to_have_text("0.05 per action")
    expect(fact(page, "default-share")).to_have_text("0 (0%)")  # every reward was a client's here
    expect(fact(page, "window")).to_have_text("none: waits forever")
    baseline = fact(page, "baseline")
    expect(baseline).to_have_attribute("data-kind", "running_mean")
    expect(baseline).to_contain_text("running mean (rate 0.2), b = ")
    assert float(baseline.get_attribute("data-value") or "nan") == now["baseline"]["value"] != 0
    assert float(fact(page, "mean-reward").get_attribute("data-value") or "nan") == history["mean_reward"]

    # the plot: one point per window of 10 rewards, the last the API's last window
    plot = page.locator("#policy-plot")
    expect(plot).to_have_attribute("data-points", "2")
    assert float(plot.get_attribute("data-last") or "nan") == history["windows"][-1]["mean_reward"]
    assert dashboard.canvas_pixels("#policy-plot")["painted"] > 500
    expect(page.locator("#policy-plot-title")).to_have_text("Mean reward per 10 rewards")

    # the probabilities for the prefilled state [1], then for a typed one: a dry run's, exactly
    wait_for_state(page, "[1]")
    assert [shown_probabilities(page, "action")] == dry_run_probabilities(live.url, policy["id"], [1])
    page.fill('#policy-state-fields input[name="x0"]', "-2.5")
    page.click("#policy-ask")
    wait_for_state(page, "[-2.5]")
    asked = dry_run(live.url, policy["id"], [-2.5])["heads"][0]["probabilities"]
    assert shown_probabilities(page, "action") == asked
    assert min(asked) >= 0.05  # the floor holds, and the page shows the floored numbers
    assert dashboard.canvas_pixels('#policy-heads figure[data-head="action"] canvas')["accented"] > 50
    page.evaluate("window.scrollTo(0, 0)")
    dashboard.screenshot("policy", DESKTOP)
    dashboard.screenshot("policy", PHONE)
    dashboard.screenshot("policy-page", PHONE, element="#policy")
    # on at phone width

    # a state that is not one: the field is marked, nothing is asked
    asks = len(dashboard.requests)
    page.fill('#policy-state-fields input[name="x0"]', "")
    page.click("#policy-ask")
    expect(page.locator('#policy-state-fields input[name="x0"]')).to_have_attribute("aria-invalid", "")
    expect(page.locator("#policy-heads-status")).to_have_text("The state needs 1 finite number.")
    assert not [r for r in dashboard.requests[asks:] if r.method == "POST"]

    # while it is open the page follows the policy: new rewards, the new version's probabilities
    page.fill('#policy-state-fields input[name="x0"]', "1")
    page.click("#policy-ask")
    wait_for_state(page, "[1]")
    reward_decisions(live.url, policy["id"], decisions=12, rewarded=12, state=[1])
    expect(fact(page, "decisions")).to_have_text("37", timeout=10_000)
    expect(fact(page, "rewards")).to_have_text("32")
    expect(fact(page, "version")).to_have_text("32")
    expect(plot).to_have_attribute("data-points", "4")
    expect(page.locator("#policy-heads")).to_have_attribute("data-version", "32")
    assert [shown_probabilities(page, "action")] == dry_run_probabilities(live.url, policy["id"], [1])

    # the window size is the user's
    page.select_option("#policy-window", "50")
    expect(plot).to_have_attribute("data-points", "1")
    expect(page.locator("#policy-plot-title")).to_have_text("Mean reward per 50 rewards")

    # Close goes back to the examples
    page.click("#policy-close")
    expect(page.locator("#policy")).to_be_hidden()
    assert dashboard.console_errors == []


def test_a_puck_world_policy_opens_from_the_list_with_a_position_to_ask_about_and_its_replay(
    dashboard: Dashboard, live: Server
) -> None:
    policy = make_policy(live.url, template="puck_world", name="puck from the list")
    page = dashboard.open().page
    page.locator(f'#policies-table a[href="#policy={policy["id"]}"]').click()
    expect(page.locator("#policy")).to_be_visible()
    assert page.url.endswith(f"#policy={policy['id']}")
    row = page.locator(f'#policies-table tr[data-id="{policy["id"]}"]')
    expect(row).to_have_class(re.compile("selected"))
    labels = page.locator("#policy-state-fields label").all_inner_texts()
    assert [label.strip() for label in labels] == ["puck x", "puck y", "target x", "target y"]
    wait_for_state(page, "[100, 100, 400, 400]")
    expected = dry_run(live.url, policy["id"], [100, 100, 400, 400])["heads"]
    assert shown_probabilities(page, "horizontal") == expected[0]["probabilities"]
    assert shown_probabilities(page, "vertical") == expected[1]["probabilities"]
    expect(fact(page, "decisions")).to_have_text("0")
    expect(fact(page, "reward-rate")).to_have_text("\u2013")
    expect(fact(page, "baseline")).to_have_text("none (the article's rule)")
    expect(fact(page, "floor")).to_have_text("none")
    expect(page.locator("#policy-plot")).to_have_attribute("data-points", "0")

    page.fill('#policy-state-fields input[name="x0"]', "450")
    page.fill('#policy-state-fields input[name="x3"]', "30")
    page.press('#policy-state-fields input[name="x3"]', "Enter")
    wait_for_state(page, "[450, 100, 400, 30]")
    expected = dry_run(live.url, policy["id"], [450, 100, 400, 30])["heads"]
    assert shown_probabilities(page, "horizontal") == expected[0]["probabilities"]
    assert shown_probabilities(page, "vertical") == expected[1]["probabilities"]

    # a Puck World policy is also replayed, as #policy=ID always did
    expect(page.locator("#policy-replay")).to_be_visible()
    page.click("#policy-replay")
    expect(page.locator("#replay-status")).to_contain_text(f"Policy {policy['id'].split('-')[0]}, version")
    page.evaluate("window.scrollTo(0, 0)")
    dashboard.screenshot("policy-puck", PHONE, element="#policy")
    assert dashboard.console_errors == []


def test_a_long_state_is_typed_in_one_box_and_a_wide_head_shows_every_action(
    dashboard: Dashboard, live: Server
) -> None:
    arms = [f"arm{i}" for i in range(10)]
    policy = make_policy(
        live.url, name="bandit", features=40, heads=[{"name": "arm", "actions": arms}], init={"seed": 3}
    )
    page = dashboard.open(f"#policy={policy['id']}").page
    box = page.locator('#policy-state-fields textarea[name="state"]')
    expect(box).to_have_value(", ".join(["1"] * 40))
    wait_for_state(page, "[1, 1, 1, 1, 1, 1, 1, 1, \u2026]")
    assert [shown_probabilities(page, "arm")] == dry_run_probabilities(live.url, policy["id"], [1] * 40)

    state = [round(0.1 * (i % 7) - 0.3, 1) for i in range(40)]
    box.fill(" ".join(map(str, state)))
    page.click("#policy-ask")
    wait_for_state(page, "[-0.3, -0.2, -0.1, 0, 0.1, 0.2, 0.3, -0.3, \u2026]")
    assert [shown_probabilities(page, "arm")] == dry_run_probabilities(live.url, policy["id"], state)

    box.fill("1, 2, 3")  # 3 numbers for 40 features: refused here, not sent
    page.click("#policy-ask")
    expect(box).to_have_attribute("aria-invalid", "")
    expect(page.locator("#policy-heads-status")).to_have_text("The state needs 40 finite numbers.")
    dashboard.screenshot("policy-bandit", PHONE, element="#policy")
    assert dashboard.console_errors == []


def test_an_unknown_policy_id_shows_the_services_404_detail(dashboard: Dashboard, live: Server) -> None:
    missing = "00000000-0000-4000-8000-000000000000"
    detail = httpx.get(f"{live.url}/v1/policies/{missing}").json()["detail"]
    page = dashboard.open(f"#policy={missing}").page
    status = page.locator("#policy-status")
    expect(status).to_have_text(detail)
    expect(status).to_have_attribute("data-status", "404")
    expect(page.locator("#policy-body")).to_be_hidden()
    expect(page.locator("#policy-replay")).to_be_hidden()
    expect(page.locator("#alerts .alert")).to_have_count(0)  # said where it applies, not as a failure
    dashboard.screenshot("policy-404", PHONE, element="#policy")
    asked = sum(missing in r.url for r in dashboard.requests)
    page.wait_for_timeout(3_000)  # longer than a refresh: a policy that is not there is not asked again
    assert sum(missing in r.url for r in dashboard.requests) == asked
    assert all("404" in e for e in dashboard.console_errors), dashboard.console_errors


def test_with_auth_required_the_policy_page_asks_for_a_key_then_shows_the_policy(
    open_dashboard: Callable[[str], Dashboard], secured: SecuredServer
) -> None:
    headers = {"Authorization": f"Bearer {secured.key}"}
    policy = make_policy(secured.server.url, headers, template="hello_world")
    board = open_dashboard(secured.server.url)
    page = board.page
    page.goto(f"{secured.server.url}/#policy={policy['id']}")
    alert = page.locator('#alerts .alert[data-key="auth"]')
    expect(alert).to_contain_text("This service needs an API key")
    expect(page.locator("#policy-body")).to_be_hidden()

    page.fill("#api-key", secured.key)
    page.get_by_role("button", name="Save").click()
    expect(page.locator("#alerts .alert")).to_have_count(0)
    expect(fact(page, "version")).to_have_text("0")
    wait_for_state(page, "[1]")
    assert board.console_errors and all("401" in e for e in board.console_errors), board.console_errors


def test_the_page_shows_the_share_of_default_rewards_and_the_window(
    dashboard: Dashboard, live: Server
) -> None:
    """The live server's worker applies the default reward once a decision's 2 s window closes."""
    policy = make_policy(live.url, template="hello_world", reward_wait_seconds=2, default_reward=-1)
    reward_decisions(live.url, policy["id"], decisions=4, rewarded=1, state=[1])  # 3 left to the default
    url = f"{live.url}/v1/policies/{policy['id']}/rewards"
    wait_until(lambda: httpx.get(url).json()["by_source"]["default"] >= 3, "3 default rewards", interval=0.1)
    page = dashboard.open(f"#policy={policy['id']}").page
    expect(fact(page, "default-share")).to_have_text("3 (75%)")
    expect(fact(page, "window")).to_have_text("2 s, then default -1")
