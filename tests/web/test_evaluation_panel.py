"""The policy page's offline evaluation, in a real browser against a real service and worker:
start one with the ticked candidates, follow it, and see the API's estimates side by side (the
table and the interval plot with the observed mean as its reference line)."""

from __future__ import annotations

import httpx
from playwright.sync_api import expect

from tests.conftest import Server
from tests.web.conftest import DESKTOP, PHONE, Dashboard
from tests.web.test_policy_page import make_policy, reward_decisions


def test_an_evaluation_started_on_the_policy_page_shows_the_apis_estimates_side_by_side(
    dashboard: Dashboard, live: Server
) -> None:
    policy = make_policy(live.url, template="hello_world", name="to evaluate", min_probability=0.05)
    reward_decisions(live.url, policy["id"], decisions=40, rewarded=40, state=[1])
    page = dashboard.open(f"#policy={policy['id']}").page
    status = page.locator("#evaluation-status")
    expect(status).to_contain_text("No evaluation yet")

    # no candidate ticked: said so, nothing asked
    for box in page.locator("#evaluation-form input[name=candidate]").all():
        box.uncheck()
    posts = len([r for r in dashboard.requests if r.method == "POST"])
    page.click("#evaluation-start")
    expect(status).to_have_text("Tick at least one candidate.")
    assert len([r for r in dashboard.requests if r.method == "POST"]) == posts

    for value in ("current", "greedy", "uniform", "logging"):
        page.check(f'#evaluation-form input[value="{value}"]')
    page.click("#evaluation-start")
    form = page.locator("#evaluation-form")
    expect(form).to_have_attribute("data-status", "succeeded", timeout=60_000)
    evaluation_id = form.get_attribute("data-evaluation")
    ev = httpx.get(f"{live.url}/v1/evaluations/{evaluation_id}").json()
    assert ev["status"] == "succeeded" and ev["decisions"] == 40
    assert [(c["kind"], c["mode"]) for c in ev["candidates"]] == [
        ("current", "sample"), ("current", "greedy"), ("uniform", "sample"), ("logging", "sample")
    ]  # fmt: skip
    expect(status).to_contain_text("40 rewarded decisions, observed mean reward")

    # the table: one row per candidate, each estimator's estimate exactly the API's
    rows = page.locator("#evaluation-rows tr")
    expect(rows).to_have_count(4)
    for i, candidate in enumerate(ev["candidates"]):
        for name in ("ips", "snips", "dr"):
            cell = rows.nth(i).locator(f'td[data-estimator="{name}"]')
            assert (
                float(cell.get_attribute("data-value") or "nan") == candidate["estimates"][name]["estimate"]
            )
    logging = rows.nth(3).locator('td[data-estimator="ips"]')
    assert abs(float(logging.get_attribute("data-value") or "nan") - ev["observed_mean"]) < 1e-9
    expect(rows.nth(1).locator("td").first).to_have_text("current, greedy")

    # the plot: every candidate's three intervals, and the observed mean as the reference line
    plot = page.locator("#evaluation-plot")
    expect(plot).to_have_attribute("data-rows", "4")
    expect(plot).to_have_attribute("data-intervals", "12")
    assert float(plot.get_attribute("data-reference") or "nan") == ev["observed_mean"]
    assert dashboard.canvas_pixels("#evaluation-plot")["accented"] > 100

    # opened again later, the page shows the latest evaluation
    page.reload()
    expect(page.locator("#evaluation-form")).to_have_attribute("data-evaluation", evaluation_id or "")
    expect(page.locator("#evaluation-rows tr")).to_have_count(4)
    page.locator(".policy-evaluation").scroll_into_view_if_needed()
    dashboard.screenshot("policy-evaluation", DESKTOP, element=".policy-evaluation")
    dashboard.screenshot("policy-evaluation", PHONE, element=".policy-evaluation")
    assert dashboard.console_errors == []
