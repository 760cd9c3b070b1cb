"""The dashboard with cameras: a dataset's frames shown per camera (pixels as stored), a policy's
versions listing the cameras they expect. A real browser against a real API with keys."""

from __future__ import annotations

import io

import httpx
import numpy as np
from playwright.sync_api import expect

from learning.algos.bc import train_bc
from tests.app.test_predict_images import camera_config, camera_demos
from tests.browser.conftest import ADMIN_KEY
from tests.client.conftest import register

ROWS, FRAME = 24, (16, 16, 3)


def camera_npz() -> tuple[bytes, np.ndarray]:
    rng = np.random.default_rng(5)
    frames = rng.integers(0, 256, size=(ROWS, *FRAME), dtype=np.uint8)
    buffer = io.BytesIO()
    np.savez(buffer, observations=rng.normal(size=(ROWS, 2)).astype(np.float32),
             actions=rng.normal(size=(ROWS, 1)).astype(np.float32),
             episode_ids=np.repeat(np.arange(2), ROWS // 2), images_top=frames)
    return buffer.getvalue(), frames


def sign_in(page, service, path: str) -> None:
    page.goto(service.url + path)
    expect(page.locator("#key-dialog")).to_be_visible()
    page.fill("#key-input", ADMIN_KEY)
    page.click("#key-dialog button[value=save]")


PIXELS = """(img) => {
  const canvas = document.createElement("canvas");
  canvas.width = img.naturalWidth;
  canvas.height = img.naturalHeight;
  const context = canvas.getContext("2d");
  context.drawImage(img, 0, 0);
  return Array.from(context.getImageData(0, 0, canvas.width, canvas.height).data);
}"""


def test_dataset_page_shows_frames_and_policy_page_lists_cameras(page, live_service, page_errors):
    content, frames = camera_npz()
    with httpx.Client(base_url=live_service.url, timeout=60,
                      headers={"Authorization": f"Bearer {ADMIN_KEY}"}) as api:
        answer = api.post("/v1/datasets", files={"file": ("cams.npz", content)}, data={"name": "cams"})
        assert answer.status_code == 201, answer.text
        dataset = answer.json()
    assert dataset["images"] == {"top": list(FRAME)}

    sign_in(page, live_service, f"/ui/datasets/{dataset['id']}")
    expect(page.locator("#frames-card")).to_be_visible()
    expect(page.locator("#dataset-frames h3")).to_contain_text("top")
    images = page.locator("#dataset-frames img")
    expect(images).to_have_count(6)
    page.wait_for_function("() => [...document.querySelectorAll('#dataset-frames img')]"
                           ".every((i) => i.complete && i.naturalWidth === 16)")
    rows = [int(images.nth(i).get_attribute("data-row")) for i in range(6)]
    assert rows[0] == 0 and rows[-1] == ROWS - 1
    for i in (0, 5):
        rgba = np.asarray(images.nth(i).evaluate(PIXELS), dtype=np.uint8).reshape(16, 16, 4)
        np.testing.assert_array_equal(rgba[..., :3], frames[rows[i]])  # PNG: lossless

    env = live_service.env
    register(env["BCSERVE_DATABASE_URL"], f"file://{env['BCSERVE_DATA_DIR']}/artifacts", "cam",
             train_bc(camera_config(), camera_demos()).policy)
    page.goto(f"{live_service.url}/ui/policies/cam")
    inputs = page.locator("#versions-table td.inputs")
    expect(inputs).to_contain_text("state 3")
    x = "\u00d7"  # the dashboard writes H x W x C with multiplication signs
    expect(inputs.locator(".badge.camera")).to_have_text([f"top 16{x}16{x}3", f"wrist 8{x}8{x}1"])
    # the 401s before the key was entered are only the browser's own log lines
    assert [e for e in page_errors if "Failed to load resource" not in e] == []
