"""Camera frames in /v1/predict: decoding and checks (``app.services.frames``), then end to end."""

from __future__ import annotations

import base64
import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from app.errors import InvalidInput, PayloadTooLarge
from app.services.frames import decode_frame, decode_images
from learning.data.demonstrations import ActionSpec, Demonstrations
from learning.train.config import TrainConfig
from tests.helpers import assert_problem, register_version

RNG = np.random.default_rng(0)
TOP = (8, 6, 3)
WRIST = (4, 4, 1)
EXPECTED = {"top": TOP, "wrist": WRIST}


def frames(shape, n: int) -> np.ndarray:
    return RNG.integers(0, 256, size=(n, *shape), dtype=np.uint8)


def png(frame: np.ndarray, *, data_url: bool = False) -> str:
    image = Image.fromarray(frame[..., 0] if frame.shape[2] == 1 else frame)
    buffer = io.BytesIO()
    image.save(buffer, format="PNG")
    text = base64.b64encode(buffer.getvalue()).decode()
    return f"data:image/png;base64,{text}" if data_url else text


def jpeg(frame: np.ndarray) -> str:
    buffer = io.BytesIO()
    Image.fromarray(frame).save(buffer, format="JPEG", quality=95)
    return base64.b64encode(buffer.getvalue()).decode()


def huge_png_header(width: int, height: int) -> str:
    """A PNG whose header declares width x height, with a few bytes of compressed zeros."""
    def chunk(kind: bytes, data: bytes) -> bytes:
        return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))
    ihdr = struct.pack(">IIBBBBB", width, height, 8, 2, 0, 0, 0)
    raw = b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IDAT", zlib.compress(b"\0" * 1000)) + \
        chunk(b"IEND", b"")
    return base64.b64encode(raw).decode()


def problem(call) -> str:  # type: ignore[no-untyped-def]
    with pytest.raises(InvalidInput) as caught:
        call()
    return caught.value.detail


class TestDecodeImages:
    def test_every_frame_form_gives_the_same_pixels(self):
        top, wrist = frames(TOP, 4), frames(WRIST, 4)
        forms = {
            "top": [png(top[0]), png(top[1], data_url=True), top[2].tolist(), top[3].tolist()],
            "wrist": [png(wrist[0]), wrist[1].tolist(), wrist[2][..., 0].tolist(),
                      png(wrist[3], data_url=True)],
        }
        out = decode_images(forms, EXPECTED, 4)
        assert out["top"].dtype == np.uint8 and out["top"].shape == (4, *TOP)
        np.testing.assert_array_equal(out["top"], top)
        np.testing.assert_array_equal(out["wrist"], wrist)

    def test_jpeg_is_decoded_as_rgb(self):
        frame = np.full(TOP, 120, dtype=np.uint8)
        out = decode_images({"top": [jpeg(frame)], "wrist": [frames(WRIST, 1)[0].tolist()]}, EXPECTED, 1)
        assert out["top"].shape == (1, *TOP)
        assert np.abs(out["top"].astype(int) - 120).max() <= 3  # lossy

    def test_cameras_set_the_batch_without_observations(self):
        out = decode_images({"top": [png(f) for f in frames(TOP, 3)]}, {"top": TOP}, None)
        assert out["top"].shape == (3, *TOP)

    def test_image_history(self):
        past = frames(TOP, 6).reshape(2, 3, *TOP)
        rows = [[png(past[0, 0]), past[0, 1].tolist(), png(past[0, 2])], [png(f) for f in past[1]]]
        out = decode_images({"top": rows}, EXPECTED, 2, history=True)
        np.testing.assert_array_equal(out["top"], past)
        assert decode_images(None, EXPECTED, 2, history=True) == {}  # optional, cameras too
        assert "row 1 has 1 past frames, row 0 has 3" in problem(
            lambda: decode_images({"top": [rows[0], rows[1][:1]]}, EXPECTED, 2, history=True))
        assert "image_history.top: row 1 frame 0 is (6, 8, 3)" in problem(lambda: decode_images(
            {"top": [rows[0], [np.zeros((6, 8, 3), int).tolist()] * 3]}, EXPECTED, 2, history=True))
        assert "image_history: unknown camera 'side'" in problem(
            lambda: decode_images({"side": rows}, EXPECTED, 2, history=True))

    @pytest.mark.parametrize(("images", "fragment"), [
        ({"top": [None]}, "images: missing camera 'wrist' (expected: top, wrist)"),
        ({"top": [], "wrist": [], "side": []}, "images: unknown camera 'side' (expected: top, wrist)"),
        ({"top": [png(frames(TOP, 1)[0])] * 2, "wrist": [[[0] * 4] * 4] * 2}, "images.top: 2 rows, but "
         "observations has 3"),
        ({"top": "abc", "wrist": []}, "images.top: must be a list with one entry per row"),
    ])
    def test_camera_and_row_count_problems(self, images, fragment):
        assert fragment in problem(lambda: decode_images(images, EXPECTED, 3))

    def test_cameras_must_agree_on_rows_without_observations(self):
        images = {"top": [png(f) for f in frames(TOP, 2)], "wrist": [png(f) for f in frames(WRIST, 3)]}
        detail = problem(lambda: decode_images(images, EXPECTED, None))
        assert "images.wrist: 3 rows, but images.top has 2" in detail

    def test_the_pixels_a_request_may_decode_are_bounded(self, monkeypatch):
        import app.services.frames as module

        one_colour = png(np.zeros(TOP, np.uint8))
        monkeypatch.setattr(module, "MAX_DECODED_BYTES", 10 * 8 * 6 * 3)
        assert decode_images({"top": [one_colour] * 10}, {"top": TOP}, 10)["top"].shape == (10, *TOP)
        with pytest.raises(PayloadTooLarge, match="images: the frames decode to"):
            decode_images({"top": [one_colour] * 11}, {"top": TOP}, 11)
        with pytest.raises(PayloadTooLarge, match="image_history"):
            decode_images({"top": [[one_colour] * 4] * 3}, {"top": TOP}, 3, history=True)

    def test_a_policy_without_cameras(self):
        assert "expected: none: this policy takes no cameras" in problem(
            lambda: decode_images({"top": []}, {}, 1))
        assert decode_images(None, {}, 1) == {}

    @pytest.mark.parametrize(("frame", "fragment"), [
        (np.zeros((6, 8, 3), int).tolist(), "is (6, 8, 3), expected (8, 6, 3)"),
        (np.zeros((8, 6), int).tolist(), "is (8, 6), expected (8, 6, 3)"),
        (np.full(TOP, 256).tolist(), "values outside 0..255"),
        (np.full(TOP, -1).tolist(), "values outside 0..255"),
        (np.full(TOP, 1.5).tolist(), "integers 0..255 (got float64"),
        (np.full(TOP, True).tolist(), "integers 0..255"),
        ([[[0, 0, 0]] * 6] * 7 + [[[0, 0]] * 6], "not a regular"),
        (7, "base64 PNG/JPEG string or an H x W x C list"),
        ("not base64!", "not valid base64"),
        (base64.b64encode(b"GIF89a....").decode(), "not a PNG or JPEG"),
        (png(np.zeros((6, 8, 3), np.uint8)), "is (6, 8, 3), expected (8, 6, 3)"),
        (png(np.zeros((8, 6, 3), np.uint8))[:60], "not a decodable PNG or JPEG"),
        ("data:image/png,abc", "data URL"),
        (huge_png_header(3000, 2000), "is (2000, 3000, 3), expected (8, 6, 3)"),
        (huge_png_header(60000, 60000), "declares an image far larger than (8, 6, 3)"),
        ("A" * 2_000_000, "characters of base64"),
    ])
    def test_bad_frames_name_the_camera_and_the_row(self, frame, fragment):
        detail = problem(lambda: decode_images({"top": [png(frames(TOP, 1)[0]), frame],
                                                "wrist": [np.zeros(WRIST, int).tolist()] * 2},
                                               EXPECTED, 2))
        assert detail.startswith("images.top: row 1 ") and fragment in detail, detail

    def test_truncated_png_data_is_refused_not_padded(self):
        data = base64.b64decode(png(frames(TOP, 1)[0]))
        cut = base64.b64encode(data[: len(data) - 30]).decode()
        assert "not a decodable" in problem(lambda: decode_frame(cut, TOP, "images.top: row 0"))

    def test_grey_and_rgba_frames_are_converted_to_the_cameras_channels(self):
        grey = np.full((8, 6, 1), 77, np.uint8)
        np.testing.assert_array_equal(decode_frame(png(grey), TOP, "x"), np.full(TOP, 77, np.uint8))
        rgba = np.concatenate([frames(TOP, 1)[0], np.full((8, 6, 1), 9, np.uint8)], axis=2)
        buffer = io.BytesIO()
        Image.fromarray(rgba).save(buffer, format="PNG")
        decoded = decode_frame(base64.b64encode(buffer.getvalue()).decode(), TOP, "x")
        np.testing.assert_array_equal(decoded, rgba[..., :3])


# --- end to end: small camera policies trained in-process, served by the app ---------------------------

CAMERAS = {"top": (16, 16, 3), "wrist": (8, 8, 1)}
STATE = 3


def camera_demos(cameras=CAMERAS, state: int = STATE, n: int = 120) -> Demonstrations:
    rng = np.random.default_rng(1)
    images = {cam: rng.integers(0, 256, size=(n, *shape), dtype=np.uint8) for cam, shape in cameras.items()}
    obs = rng.normal(size=(n, state)).astype(np.float32)
    actions = np.tanh(rng.normal(size=(n, 2))).astype(np.float32)
    return Demonstrations(obs, actions, np.repeat(np.arange(4), n // 4), images=images,
                          action_spec=ActionSpec("continuous", 2, None, [-1.0, -1.0], [1.0, 1.0]))


def camera_config(**options) -> TrainConfig:  # type: ignore[no-untyped-def]
    return TrainConfig.from_dict({"hidden_dims": [16], "max_steps": 20, "seed": 0, **options})


BLACK_TOP, BLACK_WRIST = np.zeros((16, 16, 3), int).tolist(), np.zeros((8, 8), int).tolist()
ACT_HISTORY = {"policy_type": "act", "chunk_size": 2, "history": 1, "d_model": 16, "feedforward_dim": 32}


@pytest.fixture
def served(client):
    """``cam`` (state 3 + top 16x16x3 + wrist 8x8x1), ``pixels`` (side 16x16x3, no state),
    ``arm`` (state only) registered in ``client``'s app; their loaded policies by name."""
    app = client.app
    made = {
        "cam": register_version(app, name="cam", demos=camera_demos(), config=camera_config())[0],
        "pixels": register_version(app, name="pixels", demos=camera_demos({"side": (16, 16, 3)}, state=0),
                                   config=camera_config())[0],
        "arm": register_version(app, name="arm", demos=camera_demos({}), config=camera_config())[0],
    }
    return made


def ask(client, **body):  # type: ignore[no-untyped-def]
    return client.post("/v1/predict", json={"policy": "cam", **body})


def close(got, expected) -> None:  # type: ignore[no-untyped-def]
    np.testing.assert_allclose(np.asarray(got, np.float32), expected, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("database_url", ["sqlite"], indirect=True)
class TestPredictWithFrames:
    def test_every_frame_form_gives_policy_predicts_actions(self, client, served):
        obs = RNG.normal(size=(3, STATE)).astype(np.float32)
        top, wrist = frames(CAMERAS["top"], 3), frames(CAMERAS["wrist"], 3)
        expected = served["cam"].predict(obs, images={"top": top, "wrist": wrist}).actions
        images = {"top": [png(top[0]), png(top[1], data_url=True), top[2].tolist()],
                  "wrist": [wrist[0].tolist(), wrist[1][..., 0].tolist(), png(wrist[2])]}
        answer = ask(client, observations=obs.tolist(), images=images)
        assert answer.status_code == 200, answer.text
        close(answer.json()["actions"], expected)
        row = obs[0].tolist()
        one = ask(client, observation=row, images={"top": [png(top[0])], "wrist": [png(wrist[0])]})
        close(one.json()["action"], expected[0])
        other = ask(client, observation=row, images={"top": [png(top[1])], "wrist": [png(wrist[0])]})
        assert not np.array_equal(other.json()["action"], one.json()["action"])  # the frame is used

    def test_a_policy_without_state_needs_no_observations(self, client, served):
        side = frames((16, 16, 3), 2)
        answer = client.post("/v1/predict", json={"policy": "pixels",
                                                  "images": {"side": [png(f) for f in side]}})
        assert answer.status_code == 200, answer.text
        close(answer.json()["actions"], served["pixels"].predict(None, images={"side": side}).actions)
        one = client.post("/v1/predict", json={"policy": "pixels", "observation": [],
                                               "images": {"side": [png(side[1])]}})
        close(one.json()["action"], answer.json()["actions"][1])  # an empty state, as a pixel env gives
        assert_problem(client.post("/v1/predict", json={"policy": "pixels", "images": {"side": []}}), 422)

    def test_versions_list_the_cameras_they_expect(self, client, served):
        assert client.get("/v1/policies/cam/versions/1").json()["images"] == {"top": [16, 16, 3],
                                                                             "wrist": [8, 8, 1]}
        pixels = client.get("/v1/policies/pixels/versions").json()[0]
        assert pixels["images"] == {"side": [16, 16, 3]} and pixels["observation_dim"] == 0
        assert client.get("/v1/policies/arm/versions/1").json()["images"] == {}

    @pytest.mark.parametrize(("images", "fragments"), [
        (None, ["images: missing camera 'top'"]),
        ({"top": [BLACK_TOP] * 2}, ["images: missing camera 'wrist'"]),
        ({"top": [], "wrist": [], "side": []}, ["unknown camera 'side'", "expected: top, wrist"]),
        ({"top": [BLACK_TOP], "wrist": [BLACK_WRIST] * 2},
         ["images.top: 1 rows, but observations has 2"]),
        ({"top": [BLACK_TOP, np.zeros((8, 16, 3), int).tolist()],
          "wrist": [BLACK_WRIST] * 2}, ["images.top: row 1 is (8, 16, 3), expected (16, 16, 3)"]),
        ({"top": [BLACK_TOP] * 2, "wrist": [BLACK_WRIST, "QUJD"]},
         ["images.wrist: row 1 is not a PNG or JPEG"]),
        ({"top": [np.full((16, 16, 3), 300).tolist()] * 2, "wrist": [BLACK_WRIST] * 2},
         ["images.top: row 0 has values outside 0..255"]),
        ({"top": [huge_png_header(40000, 40000)] * 2, "wrist": [BLACK_WRIST] * 2},
         ["images.top: row 0 declares an image far larger"]),
    ])
    def test_bad_frames_are_422_naming_camera_and_row(self, client, served, images, fragments):
        body = {"observations": [[0.0] * STATE] * 2, **({"images": images} if images is not None else {})}
        assert_problem(ask(client, **body), 422, *fragments)

    def test_frames_for_a_state_only_policy_and_state_for_a_camera_policy(self, client, served):
        top = {"top": [BLACK_TOP]}
        body = {"policy": "arm", "observation": [0, 0, 0], "images": top}
        assert_problem(client.post("/v1/predict", json=body), 422, "unknown camera 'top'",
                       "this policy takes no cameras")
        both = {"top": top["top"], "wrist": [BLACK_WRIST]}
        assert_problem(ask(client, images=both), 422, "observations: this policy takes a state of 3")
        assert_problem(ask(client, observation=[0, 0, 0], images=both, image_history={"top": [[]]}), 422,
                       "image_history")
        assert_problem(client.post("/v1/predict", content=b'{"policy": "cam", "images": {', headers={
            "Content-Type": "application/json"}), 422, "not valid JSON")

    def test_history_policy_takes_image_history(self, client):
        policy, _ = register_version(client.app, name="chunky", demos=camera_demos({"top": (16, 16, 3)}),
                                     config=camera_config(**ACT_HISTORY))
        obs = RNG.normal(size=(2, STATE)).astype(np.float32)
        top, past = frames((16, 16, 3), 2), frames((16, 16, 3), 2)[:, None]
        expected = policy.predict(obs, history=obs[:, None], images={"top": top}, image_history={"top": past})
        answer = client.post("/v1/predict", json={
            "policy": "chunky", "observations": obs.tolist(), "history": obs[:, None].tolist(),
            "images": {"top": [png(f) for f in top]}, "image_history": {"top": [[png(p[0])] for p in past]}})
        assert answer.status_code == 200, answer.text
        close(answer.json()["actions"], expected.actions)
        close(answer.json()["action_chunks"], expected.action_chunks)
        without = client.post("/v1/predict", json={  # the current frame stands in for the past ones
            "policy": "chunky", "observations": obs.tolist(), "history": obs[:, None].tolist(),
            "images": {"top": [png(f) for f in top]}})
        assert without.status_code == 200, without.text
        repeated = policy.predict(obs, history=obs[:, None], images={"top": top},
                                  image_history={"top": top[:, None]})
        close(without.json()["actions"], repeated.actions)
