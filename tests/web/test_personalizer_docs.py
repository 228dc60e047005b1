"""/personalizer/docs in Chromium, as a user explores it: Authorize with a key, then "Try it out"
rank in both shapes, with the page's own example and api-version, and get the 201."""

from __future__ import annotations

from collections.abc import Callable

from playwright.sync_api import Page, expect

from tests.web.conftest import Dashboard, SecuredServer

KEY_HEADER = "Ocp-Apim-Subscription-Key"


def _authorize(page: Page, key: str) -> None:
    page.click("button.authorize")
    modal = page.locator(".modal-ux")
    modal.locator("input").fill(key)
    modal.locator("button.authorize").click()
    modal.locator("button.btn-done").click()


def _try_rank(page: Page, path: str) -> None:
    operation = page.locator(".opblock").filter(
        has=page.locator(f'.opblock-summary-path[data-path="{path}"]')
    )
    operation.locator(".opblock-summary").click()
    operation.locator("button.try-out__btn").click()
    operation.locator("button.execute").click()
    expect(operation.locator(".live-responses-table tr.response .response-col_status").first).to_have_text(
        "201"
    )


def test_rank_can_be_tried_from_the_page_in_both_shapes(
    open_dashboard: Callable[[str], Dashboard], secured: SecuredServer
) -> None:
    board = open_dashboard(secured.server.url)
    page = board.page
    page.goto(f"{secured.server.url}/personalizer/docs")
    expect(page.locator(".info .title")).to_contain_text("Personalizer")
    for section in ("v1.0", "2022-09-01-preview"):
        expect(page.locator(f'.opblock-tag[data-tag="{section}"]')).to_be_visible()
    _authorize(page, secured.key)
    _try_rank(page, "/v1.0/rank")
    _try_rank(page, "/rank")

    ranks = [r for r in board.requests if r.method == "POST" and "/rank" in r.url]
    assert [r.url.removeprefix(secured.server.url) for r in ranks] == [
        "/personalizer/v1.0/rank",
        "/personalizer/rank?api-version=2022-09-01-preview",
    ]
    assert all(r.headers.get(KEY_HEADER.lower()) == secured.key for r in ranks)
    assert board.console_errors == []
