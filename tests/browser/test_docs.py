"""/docs and /redoc in a real Chromium with the internet out of reach (issue: blank page offline)."""

from __future__ import annotations

import re

from playwright.sync_api import expect

from tests.browser.conftest import READ_KEY


class TestSwaggerUI:
    def test_renders_offline_and_expands_predict(self, page, live_service, page_errors, screenshot):
        page.goto(f"{live_service.url}/docs")
        predict = page.locator(".opblock-post", has=page.locator("[data-path='/v1/predict']"))
        expect(predict.locator(".opblock-summary-method")).to_have_text("POST")
        expect(predict.locator(".opblock-summary-path")).to_have_text("/v1/predict")
        assert page.locator(".opblock").count() > 10  # every operation listed, not just one
        screenshot("operations")

        predict.locator(".opblock-summary").click()
        body = predict.locator(".opblock-body")
        expect(body).to_be_visible()
        example = body.locator(".body-param__text")  # the editable request body
        expect(example).to_have_value(re.compile(r'"policy": "cartpole"'))
        screenshot("predict-expanded")
        assert page_errors == []

    def test_authorize_then_try_predict(self, page, live_service, page_errors, screenshot):
        page.goto(f"{live_service.url}/docs")
        page.locator(".auth-wrapper button.authorize").click()
        dialog = page.locator(".modal-ux")
        expect(dialog).to_contain_text("bearer")
        dialog.locator("input").fill(READ_KEY)
        dialog.locator("button", has_text="Authorize").click()
        expect(dialog.locator("button", has_text="Logout")).to_be_visible()
        dialog.locator("button", has_text="Close").click()
        expect(page.locator(".auth-wrapper button.authorize.locked")).to_be_visible()

        predict = page.locator(".opblock-post", has=page.locator("[data-path='/v1/predict']"))
        predict.locator(".opblock-summary").click()
        predict.get_by_role("button", name="Execute").click()
        # Authenticated (not 401): the example's policy does not exist on a fresh server.
        status = predict.locator(".live-responses-table tbody .response-col_status").first
        expect(status).to_have_text(re.compile(r"^404"))
        expect(predict.locator(".live-responses-table")).to_contain_text("cartpole")
        screenshot("predict-executed")
        assert all("404" in e for e in page_errors), page_errors  # the browser logs the 404 itself


class TestRedoc:
    def test_renders_offline_and_opens_predict(self, page, live_service, page_errors, screenshot):
        page.goto(f"{live_service.url}/redoc")
        menu_item = page.locator("[role=menuitem], li label", has_text=re.compile("predict", re.I)).first
        expect(menu_item).to_be_visible()
        screenshot("reference", full_page=False)

        menu_item.click()
        section = page.locator("[data-section-id='operation/predict_v1_predict_post']")
        expect(section).to_contain_text("/v1/predict")
        expect(section).to_contain_text("cartpole")  # the request sample
        section.scroll_into_view_if_needed()
        screenshot("predict", full_page=False)
        assert page_errors == []
