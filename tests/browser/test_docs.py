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


    def test_training_body_starts_from_a_family_example(self, page, live_service, page_errors, screenshot):
        """The typed config: Try it out offers one example per policy family; the schema lists options."""
        page.goto(f"{live_service.url}/docs")
        train = page.locator(".opblock-post", has=page.locator("[data-path='/v1/training-jobs']"))
        train.locator(".opblock-summary").click()
        body = train.locator(".opblock-body")
        text = body.locator(".body-param__text")
        expect(text).to_have_value(re.compile(r'"policy_type": "mlp"'))
        chooser = body.locator(".examples-select select").first
        labels = chooser.locator("option").all_inner_texts()
        assert any("policy_type diffusion" in label for label in labels), labels
        chooser.select_option(label=next(label for label in labels if "policy_type gmm" in label))
        expect(text).to_have_value(re.compile(r'"num_modes": 3'))
        chooser.scroll_into_view_if_needed()
        screenshot("gmm-example", full_page=False)
        body.get_by_role("tab", name="Schema").first.click()
        model = body.locator(".model-box").first
        expect(model).to_contain_text("TrainingJobCreate")
        title = page.locator(".json-schema-2020-12__title", has_text=re.compile(r"^config$"))
        config = model.locator("li.json-schema-2020-12-property", has=title).first
        config.locator(".json-schema-2020-12-expand-deep-button").first.click()
        expect(config).to_contain_text("policy_type gmm")  # one schema per family: the oneOf
        expect(config).to_contain_text("num_modes")
        expect(config).to_contain_text("Mixture components")  # the field's docstring
        config.scroll_into_view_if_needed()
        screenshot("schema", full_page=False)
        assert page_errors == []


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

    def test_training_config_per_family(self, page, live_service, page_errors, screenshot):
        """config is one of a schema per policy family; choosing one lists its options, described."""
        page.goto(f"{live_service.url}/redoc")
        section = page.locator("[data-section-id='operation/create_training_job_v1_training_jobs_post']")
        section.scroll_into_view_if_needed()
        expect(section).to_contain_text("policy_type gmm (object)")
        section.get_by_role("button", name="expand config").click()  # "One of" and a button per family
        section.get_by_role("button", name="policy_type gmm").first.click()
        expect(section).to_contain_text("num_modes")
        expect(section).to_contain_text("Mixture components")
        section.get_by_text("num_modes", exact=True).first.scroll_into_view_if_needed()
        screenshot("gmm", full_page=False)
        assert page_errors == []
