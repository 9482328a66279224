import struct
import zlib

import cv2
import imagecodecs
import numpy as np
import pytest

from common.errors import WireError
from common.image_codec import (
    decode_color_jpeg,
    decode_depth,
    decode_depth_png,
    depth_m_to_mm,
    depth_mm_to_m,
    downscale_depth_mm,
    encode_color_jpeg,
    encode_depth,
    encode_depth_png,
    upscale_depth_mm,
)

RNG = np.random.default_rng(0)


def _rgb(h: int = 48, w: int = 64) -> np.ndarray:
    # Smooth gradients: JPEG-friendly, with distinct R, G, B so a BGR swap would show.
    y, x = np.mgrid[0:h, 0:w]
    return np.dstack((x * 255 // w, y * 255 // h, np.full_like(x, 40))).astype(np.uint8)


def _depth_mm(h: int = 48, w: int = 64) -> np.ndarray:
    return RNG.integers(0, 65536, size=(h, w), dtype=np.uint16)


JPEG = encode_color_jpeg(_rgb())
PNG = encode_depth_png(_depth_mm())


def test_jpeg_round_trip_is_close_and_rgb() -> None:
    rgb = _rgb()
    out = decode_color_jpeg(encode_color_jpeg(rgb, quality=95), expected_hw=(48, 64))
    assert out.shape == (48, 64, 3) and out.dtype == np.uint8
    assert np.abs(out.astype(int) - rgb).mean() < 3.0


def test_depth_png_round_trip_is_exact() -> None:
    depth = _depth_mm(480, 640)
    assert np.array_equal(decode_depth_png(encode_depth_png(depth), expected_hw=(480, 640)), depth)


def test_depth_unit_conversions() -> None:
    m = np.array([[0.0, 0.0014, 0.0016, 1.2344], [np.nan, np.inf, -1.0, 70.0]], dtype=np.float32)
    mm = depth_m_to_mm(m)
    assert mm.dtype == np.uint16
    # Rounded; NaN, inf and negative are invalid (0); beyond 65.535 m clips.
    assert mm.tolist() == [[0, 1, 2, 1234], [0, 0, 0, 65535]]
    back = depth_mm_to_m(np.array([[0, 1500]], dtype=np.uint16))
    assert back.dtype == np.float32 and np.allclose(back, [[0.0, 1.5]])


def _png(array: np.ndarray) -> bytes:
    return cv2.imencode(".png", array)[1].tobytes()


def _fake_png_header(width: int, height: int) -> bytes:
    ihdr = struct.pack(">IIBBBBB", width, height, 16, 0, 0, 0, 0)
    chunk = lambda kind, body: struct.pack(">I", len(body)) + kind + body + struct.pack(">I", zlib.crc32(kind + body))
    return b"\x89PNG\r\n\x1a\n" + chunk(b"IHDR", ihdr) + chunk(b"IEND", b"")


BAD_JPEG = {
    "empty": b"",
    "random": RNG.integers(0, 256, 2000, dtype=np.uint8).tobytes(),
    "truncated": JPEG[: len(JPEG) // 2],
    "header_only": JPEG[:20],
    "soi_random_eoi": b"\xff\xd8" + RNG.integers(0, 256, 500, dtype=np.uint8).tobytes() + b"\xff\xd9",
    "png": PNG,
    "grayscale_jpeg": cv2.imencode(".jpg", np.zeros((8, 8), np.uint8))[1].tobytes(),
    "str": "not bytes",
    "none": None,
    "array": np.frombuffer(JPEG, np.uint8),
}
BAD_PNG = {
    "empty": b"",
    "random": RNG.integers(0, 256, 2000, dtype=np.uint8).tobytes(),
    "truncated": PNG[: len(PNG) // 2],
    "truncated_end": PNG[:-1],
    "magic_only": b"\x89PNG\r\n\x1a\n",
    "jpeg": JPEG,
    "8_bit": _png(np.zeros((8, 8), np.uint8)),
    "16_bit_rgb": _png(np.zeros((8, 8, 3), np.uint16)),
    "8_bit_rgba": _png(np.zeros((8, 8, 4), np.uint8)),
    "bomb_header": _fake_png_header(100_000, 100_000),
    "no_image_data": _fake_png_header(8, 8),
    "corrupt_idat": PNG[:60] + bytes(b ^ 0x55 for b in PNG[60:-12]) + PNG[-12:],
    "bytes_list": [1, 2, 3],
    "int": 7,
}


@pytest.mark.parametrize("name", BAD_JPEG)
def test_decode_color_jpeg_rejects(name: str) -> None:
    with pytest.raises(WireError):
        decode_color_jpeg(BAD_JPEG[name])


@pytest.mark.parametrize("name", BAD_PNG)
def test_decode_depth_png_rejects(name: str) -> None:
    with pytest.raises(WireError):
        decode_depth_png(BAD_PNG[name])


def test_expected_shape_and_causes() -> None:
    with pytest.raises(WireError) as err:
        decode_color_jpeg(JPEG, expected_hw=(64, 48))
    assert err.value.cause == "shape"
    with pytest.raises(WireError) as err:
        decode_depth_png(PNG, expected_hw=(10, 10))
    assert err.value.cause == "shape"
    with pytest.raises(WireError) as err:
        decode_depth_png(BAD_PNG["8_bit"])
    assert err.value.cause == "dtype"
    with pytest.raises(WireError) as err:
        decode_color_jpeg(b"\x00\x01")
    assert err.value.cause == "jpeg"
    assert decode_color_jpeg(bytearray(JPEG)).shape == (48, 64, 3)  # bytes-like is fine


@pytest.mark.parametrize("decode, data", [(decode_color_jpeg, JPEG), (decode_depth_png, PNG)])
def test_mutated_bytes_decode_or_raise_wire_error(decode, data: bytes) -> None:
    rng = np.random.default_rng(1)
    for _ in range(150):
        buf = bytearray(data)
        for i in rng.integers(0, len(buf), size=rng.integers(1, 8)):
            buf[i] = int(rng.integers(0, 256))
        try:
            out = decode(bytes(buf))
        except WireError:
            continue
        assert out.dtype in (np.uint8, np.uint16) and out.ndim in (2, 3)


def test_encoders_reject_wrong_arrays() -> None:
    with pytest.raises(ValueError):
        encode_color_jpeg(np.zeros((4, 4), np.uint8))
    with pytest.raises(ValueError):
        encode_color_jpeg(np.zeros((4, 4, 3), np.float32))
    with pytest.raises(ValueError):
        encode_depth_png(np.zeros((4, 4), np.float32))


@pytest.mark.parametrize("codec", ["zstd", "png"])
def test_depth_codecs_are_lossless(codec: str) -> None:
    rng = np.random.default_rng(3)
    depth = rng.integers(0, 65535, size=(48, 64), dtype=np.uint16)
    depth[:10] = 0  # no reading
    assert np.array_equal(decode_depth(encode_depth(depth, codec), codec, (48, 64)), depth)


ZSTD = encode_depth(np.full((48, 64), 1234, np.uint16), "zstd")
BAD_ZSTD = {
    "empty": b"",
    "short": ZSTD[:10],
    "truncated": ZSTD[:-3],
    "wrong size for the camera": encode_depth(np.zeros((10, 10), np.uint16), "zstd"),
    "bytes not uint16": bytes(imagecodecs.blosc2_encode(np.zeros((48, 64 * 2), np.uint8), typesize=1)),
    "corrupt body": ZSTD[:16] + bytes(len(ZSTD) - 16),
    "random": bytes(np.random.default_rng(0).integers(0, 256, 400, dtype=np.uint8)),
}


@pytest.mark.parametrize("name", BAD_ZSTD)
def test_decode_depth_zstd_refuses_with_a_cause(name: str) -> None:
    with pytest.raises(WireError) as err:
        decode_depth(BAD_ZSTD[name], "zstd", (48, 64))
    assert err.value.cause in ("zstd", "shape")


def test_an_unknown_depth_codec_is_refused() -> None:
    with pytest.raises(WireError, match="codec"):
        decode_depth(ZSTD, "rvl", (48, 64))


# --- a thin link's depth in blocks (DepthFrame.scale) ---------------------------------------


def _scene_mm(h: int = 96, w: int = 128, noise_mm: float = 3.0) -> tuple[np.ndarray, np.ndarray]:
    """A slanted table at ~1 m, a box 300 mm in front of it, a strip with no readings:
    (the truth in float mm, 0 = none; the noisy uint16 frame a sensor gives)."""
    y, x = np.mgrid[0:h, 0:w]
    truth = 1000.0 + 2.0 * x + 1.0 * y
    truth[24:56, 32:80] = 700.0
    truth[72:80, :] = 0.0
    noisy = np.rint(truth + np.random.default_rng(5).normal(0.0, noise_mm, truth.shape)).astype(np.uint16)
    noisy[truth == 0] = 0
    return truth, noisy


@pytest.mark.parametrize("scale", [2, 4])
def test_a_depth_in_blocks_comes_back_on_the_cameras_grid_where_the_surfaces_are(scale: int) -> None:
    truth, noisy = _scene_mm()
    small = downscale_depth_mm(noisy, scale)
    assert small.shape == (96 // scale, 128 // scale) and small.dtype == np.uint16
    back = upscale_depth_mm(small, scale)
    assert back.shape == noisy.shape and back.dtype == np.uint16
    seen = (back > 0) & (truth > 0)
    assert not ((back > 0) & (truth == 0)).any()  # no reading is made up where there was none
    error = np.abs(back.astype(float) - truth)[seen]
    # Never a depth between the table and the box (a blend would be up to 300 mm off): every
    # pixel is within the noise of one of the two surfaces.
    assert error.max() < 6 * 3.0, error.max()
    # Block means at the blocks' centres: no shift of the surface (picking one pixel per block
    # would put the 2 mm/px slope ~1-3 mm off), and less noise than one pixel's.
    table = (truth > 900) & seen
    assert abs(float(np.mean(back[table] - truth[table]))) < 0.5
    assert float(np.std(back[table] - truth[table])) < 3.0
    assert seen.sum() > 0.8 * (truth > 0).sum()  # edges cost a block or so, not the image


def test_a_block_that_spans_an_edge_or_a_hole_has_no_reading() -> None:
    depth = np.full((4, 4), 1000, np.uint16)
    depth[0, 0] = 1300  # an edge inside the top-left block
    depth[3, 3] = 0  # a hole inside the bottom-right one
    assert downscale_depth_mm(depth, 2).tolist() == [[0, 1000], [1000, 0]]
    assert downscale_depth_mm(depth, 1) is depth
    with pytest.raises(ValueError, match="blocks"):
        downscale_depth_mm(np.zeros((6, 5), np.uint16), 2)


def test_a_depth_in_blocks_is_a_quarter_of_the_bytes_or_less() -> None:
    _, noisy = _scene_mm(480, 640)
    full = len(encode_depth(noisy, "zstd"))
    assert len(encode_depth(downscale_depth_mm(noisy, 2), "zstd")) < 0.3 * full
    assert len(encode_depth(downscale_depth_mm(noisy, 4), "zstd")) < 0.1 * full
