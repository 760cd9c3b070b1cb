"""Camera frames in /v1/predict: decoding and checks (``app.services.frames``), then end to end."""

from __future__ import annotations

import base64
import io
import struct
import zlib

import numpy as np
import pytest
from PIL import Image

from app.errors import InvalidInput
from app.services.frames import decode_frame, decode_images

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
