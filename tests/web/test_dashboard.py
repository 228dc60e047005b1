"""The dashboard in a real browser, against a real service with a worker: the article's
examples work through the public API, errors reach the user, nothing is loaded from outside."""

from __future__ import annotations

import re
from collections.abc import Callable

import httpx
from fastapi.testclient import TestClient
from playwright.sync_api import expect

from service.app import create_app
from service.auth.keys import create_key, revoke_key
from service.config import Settings
from service.db import make_engine, make_sessionmaker, transaction
from tests.conftest import Server
from tests.web.conftest import DESKTOP, PHONE, Dashboard, SecuredServer

JOB_TIMEOUT_MS = 40_000
BIG_SEED = 2**53 + 1  # the first integer a JavaScript number cannot hold


def wait_job_status(board: Dashboard, status: str) -> None:
    board.page.wait_for_selector(f'#job-status[data-status="{status}"]', timeout=JOB_TIMEOUT_MS)


def test_the_page_is_served_at_root_with_its_own_assets_only(dashboard: Dashboard, live: Server) -> None:
    r = httpx.get(f"{live.url}/")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    assert "default-src 'self'" in r.headers["content-security-policy"]
    dashboard.open()
    page = dashboard.page
    for section in ("Hello World", "Puck World training", "Puck World replay", "Jobs and policies"):
        expect(page.get_by_role("heading", name=section, exact=True)).to_be_visible()
    urls = [req.url for req in dashboard.requests]
    assert f"{live.url}/static/web/js/main.js" in urls
    assert any(u.startswith(f"{live.url}/v1/jobs?") for u in urls)
    assert any(u.startswith(f"{live.url}/v1/policies?") for u in urls)
    assert dashboard.external_requests() == []
    assert dashboard.console_errors == []
    assert "/" not in httpx.get(f"{live.url}/openapi.json").json()["paths"]  # the page is not part of the API


def test_hello_world_target_probability_rises_past_0_6_and_reset_starts_afresh(
    dashboard: Dashboard, live: Server
) -> None:
    page = dashboard.open().page
    page.select_option("#hello-speed", "0")
    page.get_by_role("button", name="right", exact=True).click()
    expect(page.get_by_role("button", name="right", exact=True)).to_have_attribute("aria-pressed", "true")
    page.wait_for_function(
        """() => Number(document.querySelector('#hello-probabilities li[data-action="right"]')
                         .dataset.probability) > 0.6""",
        timeout=30_000,
    )
    page.click("#hello-run")  # pause
    expect(page.locator("#hello-run")).to_have_text("Start")
    policy_id = page.evaluate("localStorage.getItem('pgs.helloPolicy')")
    policy = httpx.get(f"{live.url}/v1/policies/{policy_id}").json()
    assert policy["template"] == "hello_world" and policy["version"] > 0  # the rewards reached the service
    greedy = httpx.post(
        f"{live.url}/v1/policies/{policy_id}/decisions",
        json={"state": [1], "mode": "greedy", "record": False},
    ).json()
    assert greedy["heads"][0]["label"] == "right"
    shown = float(
        page.locator('#hello-probabilities li[data-action="right"]').get_attribute("data-probability") or 0
    )
    assert abs(shown - greedy["heads"][0]["probabilities"][2]) < 0.1  # the page shows the service's numbers
    dashboard.screenshot("hello-world", DESKTOP)

    page.click("#hello-reset")
    page.wait_for_function("(old) => localStorage.getItem('pgs.helloPolicy') !== old", arg=policy_id)
    fresh = page.evaluate("localStorage.getItem('pgs.helloPolicy')")
    assert httpx.get(f"{live.url}/v1/policies/{fresh}").json()["version"] == 0
    assert httpx.get(f"{live.url}/v1/policies/{policy_id}").status_code == 404  # the scratch policy is gone
    assert dashboard.console_errors == []


def test_puck_world_job_from_the_form_plots_its_rewards_succeeds_and_replays(
    dashboard: Dashboard, live: Server
) -> None:
    page = dashboard.open().page
    page.fill('#train-form input[name="epochs"]', "60")
    page.fill('#train-form input[name="seed"]', str(BIG_SEED))
    page.select_option('#train-form select[name="objective"]', "probability")
    page.click("#train-submit")
    wait_job_status(dashboard, "succeeded")
    job_id = page.locator("#job-link").get_attribute("title")
    job = httpx.get(f"{live.url}/v1/jobs/{job_id}").json()
    assert job["status"] == "succeeded" and job["progress"]["epochs"] == 60
    assert job["seed"] == BIG_SEED  # not rounded to a double on the way
    expect(page.locator("#job-figures")).to_contain_text(f"seed {BIG_SEED}")

    # the plot has one point per 10 epochs, the same as the API's own windows
    windows = httpx.get(f"{live.url}/v1/jobs/{job_id}/history", params={"window": 10}).json()["points"]
    plot = page.locator("#reward-plot")
    expect(plot).to_have_attribute("data-points", str(len(windows)))
    assert len(windows) == 6
    assert float(plot.get_attribute("data-last") or "nan") == windows[-1]["mean_return"]
    assert dashboard.canvas_pixels("#reward-plot")["painted"] > 500
    expect(page.locator("#job-progress")).to_have_attribute("value", "60")
    expect(page.locator("#job-cancel")).to_be_disabled()
    expect(page.locator("#job-stream")).to_have_text("ended")

    # the replay animates an episode of the job's policy, and shows its two distributions
    page.locator("#replay").scroll_into_view_if_needed()
    page.wait_for_function(
        "() => Number(document.querySelector('#replay-canvas').dataset.rollouts || 0) >= 1"
        " && Number(document.querySelector('#replay-canvas').dataset.step || 0) > 5"
    )
    expect(page.locator("#replay-status")).to_contain_text(
        f"Policy {job['policy_id'].split('-')[0]}, version"
    )
    world = dashboard.canvas_pixels("#replay-canvas")
    assert world["painted"] > 1000 and world["accented"] > 10, world  # the arena, the trail, the puck
    for head in ("#dist-horizontal", "#dist-vertical"):
        page.wait_for_function(
            "(s) => document.querySelector(s).getContext('2d')"
            ".getImageData(0, 0, 2000, 2000).data.some((v, i) => i % 4 === 3 && v > 0)",
            arg=head,
        )
        assert dashboard.canvas_pixels(head)["painted"] > 200
    # the job is in the list, succeeded, and marked as the one being watched
    row = page.locator(f'#jobs-table tr[data-id="{job_id}"]')
    expect(row).to_have_attribute("data-status", "succeeded", timeout=10_000)
    expect(row).to_have_class(re.compile("selected"))
    page.evaluate("window.scrollTo(0, 0)")
    dashboard.screenshot("training", DESKTOP)
    dashboard.screenshot("training", PHONE)
    assert dashboard.console_errors == []


def test_a_job_started_with_curl_is_listed_and_can_be_watched(dashboard: Dashboard, live: Server) -> None:
    job = httpx.post(
        f"{live.url}/v1/jobs", json={"environment": "puck_world", "epochs": 40, "seed": 5}
    ).json()
    page = dashboard.open().page
    link = page.locator(f'#jobs-table tr[data-id="{job["id"]}"] a[href="#job={job["id"]}"]')
    link.click()
    expect(page.locator("#job-link")).to_have_attribute("title", job["id"])
    wait_job_status(dashboard, "succeeded")
    expect(page.locator("#reward-plot")).to_have_attribute("data-points", "4")
    assert page.url.endswith(f"#job={job['id']}")
    # the seed the service drew (up to 2^63) is shown digit for digit, here and in its JSON
    expect(page.locator("#job-figures")).to_contain_text(f"seed {job['seed']}")
    page.click("#job-link")
    expect(page.locator("#json-body")).to_contain_text(f'"seed": {job["seed"]},')
    page.keyboard.press("Escape")

    # the same job, opened by its link in a fresh page
    other = dashboard.page.context.new_page()
    other.goto(f"{live.url}/#job={job['id']}")
    expect(other.locator("#job-status")).to_have_attribute("data-status", "succeeded")
    expect(other.locator("#reward-plot")).to_have_attribute("data-points", "4")
    other.close()
    assert dashboard.console_errors == []


def test_cancel_stops_a_running_job_that_is_followed_by_polling_without_event_source(
    dashboard: Dashboard, live: Server
) -> None:
    dashboard.page.add_init_script("delete window.EventSource")
    page = dashboard.open().page
    page.fill('#train-form input[name="epochs"]', "1000000")
    page.click("#train-submit")
    expect(page.locator("#job-stream")).to_have_text("polling every 1 s")
    page.wait_for_function("() => Number(document.querySelector('#job-progress').value) > 0")
    expect(page.locator("#job-cancel")).to_be_enabled()
    page.click("#job-cancel")
    wait_job_status(dashboard, "cancelled")
    job = httpx.get(f"{live.url}/v1/jobs/{page.locator('#job-link').get_attribute('title')}").json()
    assert job["status"] == "cancelled" and 0 < job["progress"]["epoch"] < 1_000_000
    expect(page.locator("#job-cancel")).to_be_disabled()
    page.wait_for_function("() => Number(document.querySelector('#reward-plot').dataset.points) > 0")  # kept
    assert not any(r.url.endswith("/events") for r in dashboard.requests)
    assert dashboard.console_errors == []


def test_api_errors_are_shown_next_to_the_field_and_in_an_alert(dashboard: Dashboard, live: Server) -> None:
    before = httpx.get(f"{live.url}/v1/jobs").json()["total"]
    page = dashboard.open().page
    page.fill('#train-form input[name="trajectories_per_update"]', "0")
    page.click("#train-submit")
    alert = page.locator('#alerts .alert[data-key="train"]')
    expect(alert).to_contain_text("422")
    expect(alert).to_contain_text("trajectories_per_update")
    field = page.locator('#train-form input[name="trajectories_per_update"]')
    expect(field).to_have_attribute("aria-invalid", "")
    expect(page.locator("#train-form .field-error")).to_have_count(1)

    page.fill('#train-form input[name="trajectories_per_update"]', "1")
    page.fill('#train-form input[name="epochs"]', "5000000")  # beyond PGS_MAX_EPOCHS
    page.click("#train-submit")
    expect(alert).to_contain_text("1,000,000")
    expect(alert).not_to_contain_text("\u00d7")  # a new error, not a repeat of the first
    assert httpx.get(f"{live.url}/v1/jobs").json()["total"] == before  # nothing was created

    page.evaluate("window.scrollTo(0, 0)")
    dashboard.screenshot("errors", PHONE)
    alert.get_by_role("button", name="Dismiss").click()
    expect(alert).to_have_count(0)


def test_with_auth_required_a_401_asks_for_a_key_and_the_saved_key_is_sent_on_every_request(
    open_dashboard: Callable[[str], Dashboard], secured: SecuredServer
) -> None:
    board = open_dashboard(secured.server.url)
    page = board.page
    page.goto(f"{secured.server.url}/")
    alert = page.locator('#alerts .alert[data-key="auth"]')
    expect(alert).to_contain_text("This service needs an API key")
    expect(alert).to_have_attribute("data-status", "401")
    expect(page.locator("#alerts .alert")).to_have_count(1)  # one alert for every refused request
    expect(page.locator("#api-key")).to_have_class(re.compile("needs-key"))
    board.screenshot("api-key-needed", DESKTOP)

    page.fill("#api-key", "pgs_0000000000000000_" + "x" * 43)  # well formed, but no such key
    page.get_by_role("button", name="Save").click()
    expect(alert).to_contain_text("refused this API key")

    page.fill("#api-key", secured.key)
    page.get_by_role("button", name="Save").click()
    expect(page.locator("#alerts .alert")).to_have_count(0)
    expect(page.locator("#api-key")).not_to_have_class(re.compile("needs-key"))
    assert page.evaluate("localStorage.getItem('pgs.apiKey')") == secured.key
    saved_at = len(board.requests)

    # a job followed with a key: EventSource cannot send the header, fetch() streams the events
    page.fill('#train-form input[name="epochs"]', "30")
    page.click("#train-submit")
    expect(page.locator("#job-stream")).to_have_text(re.compile("event stream \\(fetch\\)|ended"))
    wait_job_status(board, "succeeded")
    expect(page.locator("#reward-plot")).to_have_attribute("data-points", "3")
    page.locator("#replay").scroll_into_view_if_needed()
    page.wait_for_function(
        "() => Number(document.querySelector('#replay-canvas').dataset.rollouts || 0) >= 1"
    )
    api_calls = [r for r in board.requests[saved_at:] if "/v1/" in r.url]
    assert any(r.url.endswith("/events") for r in api_calls)
    assert any("/rollout" in r.url for r in api_calls) and any(r.method == "POST" for r in api_calls)
    unsent = [r.url for r in api_calls if r.headers.get("authorization") != f"Bearer {secured.key}"]
    assert unsent == []
    # the browser logs each refused request; nothing else went wrong
    assert board.console_errors and all("401" in e for e in board.console_errors), board.console_errors

    page.get_by_role("button", name="Clear").click()
    assert page.evaluate("localStorage.getItem('pgs.apiKey')") is None
    expect(page.locator('#alerts .alert[data-key="auth"]')).to_contain_text("needs an API key")


def test_a_key_revoked_while_its_job_is_followed_stops_the_stream_with_a_401(
    open_dashboard: Callable[[str], Dashboard], secured: SecuredServer
) -> None:
    database_url = secured.server.env["PGS_DATABASE_URL"]
    engine = make_engine(database_url)
    with transaction(make_sessionmaker(engine)) as session:
        key = create_key(session, "revoked while watching").token
    headers = {"Authorization": f"Bearer {key}"}
    job = httpx.post(
        f"{secured.server.url}/v1/jobs",
        json={"environment": "puck_world", "epochs": 100_000},
        headers=headers,
    ).json()
    board = open_dashboard(secured.server.url)
    page = board.page
    page.goto(f"{secured.server.url}/")
    page.evaluate("(key) => localStorage.setItem('pgs.apiKey', key)", key)
    page.goto(f"{secured.server.url}/#job={job['id']}")
    expect(page.locator("#job-stream")).to_have_text(re.compile("event stream \\(fetch\\)"))
    wait_job_status(board, "running")
    with transaction(make_sessionmaker(engine)) as session:
        revoke_key(session, "revoked while watching")
    engine.dispose()
    alert = page.locator('#alerts .alert[data-key="auth"]')
    expect(alert).to_have_attribute("data-status", "401")
    expect(alert).to_contain_text("refused this API key")
    # the problem is shown as an error, not taken for a job that ended
    expect(page.locator("#job-stream")).to_have_text("stopped: the API key was refused (401)")
    expect(page.locator("#job-status")).to_have_attribute("data-status", "running")
    streams = [r for r in board.requests if r.url.endswith(f"/jobs/{job['id']}/events")]
    assert len(streams) == 1  # the stream was closed, not retried or replaced by polling with a dead key
    with TestClient(create_app(Settings(database_url=database_url))) as admin:  # auth off: the operator
        assert admin.post(f"/v1/jobs/{job['id']}/cancel").status_code == 200
