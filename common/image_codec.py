"""The one place images are encoded and decoded for the wire (OpenCV codecs).

Colour travels as JPEG (RGB in, RGB out; OpenCV works in BGR internally). Depth travels
lossless as uint16 millimetres (0 = invalid), in one of ``DEPTH_CODECS``: ``zstd`` (Blosc2:
byte shuffle then zstd level 1, through imagecodecs; chosen by measurement, see remote_site/README.md)
or a 16-bit grayscale ``png``. Decoders check the container
header before handing bytes to OpenCV, so malformed, truncated, oversized or wrong-kind
images are rejected with ``WireError`` and never reach a decoder that might allocate
gigabytes or return a half-decoded picture.
"""

from __future__ import annotations

import struct

import cv2
import imagecodecs
import numpy as np

from common.errors import WireError
from common.messages import DEPTH_CODECS

# Measured here on a 640x480 depth frame: levels 1/2/3 encode a noisy frame in ~8/8.4/12 ms
# (171/171/164 KiB) and a clean one in 3.5/3.6/3.9 ms (21/20/19 KiB); decode ~1.5-2.8 ms.
# Size barely changes, so the fastest level wins.
PNG_COMPRESSION_LEVEL = 1
MAX_IMAGE_PIXELS = 4096 * 4096  # refuse headers that ask for more (decompression bombs)

_PNG_MAGIC = b"\x89PNG\r\n\x1a\n"
# The "up" row filter alone encodes noisy depth ~25 % faster than the adaptive default
# (6.3 vs 8.7 ms at 640x480) for ~5 % more bytes; older OpenCV lacks the flag.
_PNG_PARAMS = [cv2.IMWRITE_PNG_COMPRESSION, PNG_COMPRESSION_LEVEL]
if hasattr(cv2, "IMWRITE_PNG_FILTER"):
    _PNG_PARAMS += [cv2.IMWRITE_PNG_FILTER, cv2.IMWRITE_PNG_FILTER_UP]
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_JPEG_SOI, _JPEG_EOI = b"\xff\xd8", b"\xff\xd9"
# Start-of-frame markers (all SOFn except DHT C4, JPG C8, DAC CC) carry the image size.
_JPEG_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}


def encode_color_jpeg(rgb: np.ndarray, quality: int = 85) -> bytes:
    """(H, W, 3) uint8 RGB -> JPEG bytes."""
    if not isinstance(rgb, np.ndarray) or rgb.dtype != np.uint8 or rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected an (H, W, 3) uint8 RGB array, got {_describe(rgb)}")
    if not 1 <= quality <= 100:
        raise ValueError(f"quality must be in [1, 100], got {quality}")
    ok, buf = cv2.imencode(".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)])
    if not ok:
        raise ValueError("OpenCV failed to encode the JPEG")
    return buf.tobytes()


def decode_color_jpeg(data: bytes, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """JPEG bytes -> (H, W, 3) uint8 RGB. Raises WireError on anything else."""
    data = _as_bytes(data, "jpeg")
    if not (data.startswith(_JPEG_SOI) and data.endswith(_JPEG_EOI)):
        raise WireError("not a complete JPEG (missing start or end marker)", cause="jpeg")
    height, width, channels = _jpeg_header(data)
    if channels != 3:
        raise WireError(f"JPEG has {channels} components, expected 3 (colour)", cause="channels")
    _check_size(height, width, expected_hw)
    # Ignore EXIF orientation: the decoded size must be the size the header states.
    bgr = _imdecode(data, cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION, "jpeg")
    if bgr.dtype != np.uint8 or bgr.shape != (height, width, 3):
        raise WireError(f"JPEG decoded to {_describe(bgr)}, expected ({height}, {width}, 3) uint8", cause="shape")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def encode_depth_png(depth_mm: np.ndarray) -> bytes:
    """(H, W) uint16 millimetres -> lossless 16-bit grayscale PNG bytes."""
    if not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise ValueError(f"expected an (H, W) uint16 array, got {_describe(depth_mm)}")
    ok, buf = cv2.imencode(".png", depth_mm, _PNG_PARAMS)
    if not ok:
        raise ValueError("OpenCV failed to encode the PNG")
    return buf.tobytes()


def decode_depth_png(data: bytes, expected_hw: tuple[int, int] | None = None) -> np.ndarray:
    """16-bit grayscale PNG bytes -> (H, W) uint16. Raises WireError on anything else."""
    data = _as_bytes(data, "png")
    if len(data) < 33 or not data.startswith(_PNG_MAGIC) or data[12:16] != b"IHDR":
        raise WireError("not a PNG (bad signature or header)", cause="png")
    if not data.endswith(_PNG_IEND):
        raise WireError("PNG is truncated (no IEND chunk at the end)", cause="png")
    width, height, bit_depth, colour_type = struct.unpack(">IIBB", data[16:26])
    if bit_depth != 16 or colour_type != 0:
        raise WireError(
            f"PNG is bit depth {bit_depth}, colour type {colour_type}; expected 16-bit grayscale (type 0)",
            cause="dtype",
        )
    _check_size(height, width, expected_hw)
    depth = _imdecode(data, cv2.IMREAD_UNCHANGED, "png")
    if depth.dtype != np.uint16 or depth.shape != (height, width):
        raise WireError(f"PNG decoded to {_describe(depth)}, expected ({height}, {width}) uint16", cause="dtype")
    return depth


_BLOSC2_HEADER = struct.Struct("<BBBBiii")  # version, versionlz, flags, typesize, nbytes, blocksize, cbytes
_BLOSC2_EXTENDED = 0x05  # both shuffle bits in ``flags``: a 32-byte extended header follows
_BLOSC2_SPECIALS = {
    0: "none",
    1: "zeros",
}  # byte 31, bits 4-6: what a chunk may stand for (an all-zero depth is "zeros";
# "uninit" would hand out whatever memory the receiver had there, and the camera never sends "nan" or "value")


def encode_depth(depth_mm: np.ndarray, codec: str) -> bytes:
    """(H, W) uint16 millimetres -> bytes in ``codec`` (one of DEPTH_CODECS), lossless."""
    if codec == "png":
        return encode_depth_png(depth_mm)
    if codec != "zstd":
        raise ValueError(f"depth codec {codec!r} is not one of {DEPTH_CODECS}")
    if not isinstance(depth_mm, np.ndarray) or depth_mm.dtype != np.uint16 or depth_mm.ndim != 2:
        raise ValueError(f"expected an (H, W) uint16 array, got {_describe(depth_mm)}")
    # One thread: the camera already runs colour and depth in parallel on a 2-core host.
    return bytes(
        imagecodecs.blosc2_encode(
            np.ascontiguousarray(depth_mm), level=1, compressor="zstd", shuffle="shuffle", typesize=2, numthreads=1
        )
    )


def decode_depth(data: bytes, codec: str, expected_hw: tuple[int, int]) -> np.ndarray:
    """Bytes in ``codec`` -> (H, W) uint16 of the expected size. Raises WireError on anything else.

    A zstd frame carries no image size, so the receiver's (from CameraInfo) is required; its
    header's sizes are checked against it before anything is decompressed."""
    if codec == "png":
        return decode_depth_png(data, expected_hw)
    if codec != "zstd":
        raise WireError(f"depth codec {codec!r} is not one of {DEPTH_CODECS}", cause="codec")
    data = _as_bytes(data, "zstd")
    height, width = expected_hw
    _check_size(height, width, None)
    if len(data) < _BLOSC2_HEADER.size:
        raise WireError(f"zstd depth of {len(data)} bytes is shorter than its header", cause="zstd")
    _version, _lz, _flags, typesize, nbytes, _block, cbytes = _BLOSC2_HEADER.unpack_from(data)
    if typesize != 2 or nbytes != height * width * 2 or cbytes != len(data):
        raise WireError(
            f"zstd depth header says {nbytes} bytes of {typesize}-byte items in {cbytes} bytes; "
            f"expected {height * width * 2} of 2 in {len(data)}",
            cause="zstd",
        )
    if _flags & _BLOSC2_EXTENDED == _BLOSC2_EXTENDED:
        special = (data[31] >> 4) & 0x7 if len(data) >= 32 else None
        if special not in _BLOSC2_SPECIALS:
            raise WireError(
                f"zstd depth is a Blosc2 special chunk of kind {special} (or its header is cut): "
                f"only {sorted(_BLOSC2_SPECIALS.values())} are depth",
                cause="zstd",
            )
    try:
        raw = imagecodecs.blosc2_decode(data, numthreads=1)
    except imagecodecs.Blosc2Error as exc:
        raise WireError(f"zstd depth does not decode: {exc}", cause="zstd") from exc
    if len(raw) != height * width * 2:
        raise WireError(f"zstd depth decoded to {len(raw)} bytes, expected {height * width * 2}", cause="zstd")
    return np.frombuffer(raw, dtype=np.uint16).reshape(height, width)


def depth_m_to_mm(depth_m: np.ndarray) -> np.ndarray:
    """Metres -> uint16 millimetres: rounded, clipped to 0..65535, NaN/inf/negative -> 0.

    float32 depth (the camera's) is scaled in float32, in place on one buffer: 0.75 ms
    against 2.5 ms a 640x480 frame, and the same millimetres but at exact half-millimetre
    ties (none in depth already quantised to 1 mm, as the sensor models' is)."""
    depth_m = np.asarray(depth_m)
    dtype = np.float32 if depth_m.dtype == np.float32 else np.float64
    mm = np.multiply(depth_m, dtype(1000.0), dtype=dtype)
    np.nan_to_num(mm, copy=False, nan=0.0, posinf=0.0, neginf=0.0)
    np.clip(mm, 0.0, 65535.0, out=mm)
    return np.rint(mm, out=mm).astype(np.uint16)


# A depth block (downscale) or an interpolated pixel (upscale) spans a depth edge when its
# readings differ by more than this (20 mm, or 3 % of the depth: the noise of the far
# overhead view alone spans ~50 mm in a 4x4 block).
EDGE_MM, EDGE_FRACTION = 20, 0.03


def _edge_mm(depth_mm: np.ndarray) -> np.ndarray:
    return np.maximum(np.float32(EDGE_MM), depth_mm * np.float32(EDGE_FRACTION))


def downscale_depth_mm(depth_mm: np.ndarray, scale: int) -> np.ndarray:
    """(H, W) uint16 mm -> (H / scale, W / scale): each scale x scale block's mean (rounded),
    or 0 (no reading) where the block has a pixel without one or spans a depth edge.

    A mean, not every scale-th pixel: a sample stands for its block's centre, so a surface
    comes back where it is (picking one pixel of each block shifts it by half a pixel, ~0.9 mm
    at 1 m), with the noise averaged over the block. Mixed blocks are dropped, never blended
    into depths between the two surfaces (flying pixels). ~0.5 ms at 640x480."""
    if scale == 1:
        return depth_mm
    height, width = depth_mm.shape
    if height % scale or width % scale:
        raise ValueError(f"a {width}x{height} depth does not divide into {scale}x{scale} blocks")
    views = [depth_mm[i::scale, j::scale] for i in range(scale) for j in range(scale)]
    high, low, total = views[0].copy(), views[0].copy(), views[0].astype(np.uint32)
    for view in views[1:]:
        np.maximum(high, view, out=high)
        np.minimum(low, view, out=low)
        total += view
    mean = (total + scale * scale // 2) // (scale * scale)
    mean[(low == 0) | (high - low > _edge_mm(low))] = 0
    return mean.astype(np.uint16)


def upscale_depth_mm(small_mm: np.ndarray, scale: int) -> np.ndarray:
    """A :func:`downscale_depth_mm` image back on the camera's grid, (H, W) uint16 mm.

    Bilinear between block centres (a plane comes back a plane) where a block and its eight
    neighbours all have readings within the edge bound of each other (``EDGE_MM``,
    ``EDGE_FRACTION``); near an edge or a missing reading, the pixel's own block (nearest),
    never a blend of two surfaces. A pixel is 0 only where its block is. ~0.5 ms at 640x480."""
    if scale == 1:
        return small_mm
    size = (small_mm.shape[1] * scale, small_mm.shape[0] * scale)
    out = cv2.resize(small_mm, size, interpolation=cv2.INTER_LINEAR)
    kernel = np.ones((3, 3), np.uint8)
    high, low = cv2.dilate(small_mm, kernel), cv2.erode(small_mm, kernel)
    near_edge = (low == 0) | (high - low > _edge_mm(low))
    if near_edge.any():
        mask = cv2.resize(near_edge.view(np.uint8), size, interpolation=cv2.INTER_NEAREST).view(bool)
        np.copyto(out, cv2.resize(small_mm, size, interpolation=cv2.INTER_NEAREST), where=mask)
    return out


def depth_mm_to_m(depth_mm: np.ndarray) -> np.ndarray:
    """uint16 millimetres -> float32 metres (0 stays 0 = invalid)."""
    return np.asarray(depth_mm).astype(np.float32) * np.float32(0.001)


def _as_bytes(data: object, cause: str) -> bytes:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise WireError(f"expected bytes, got {type(data).__name__}", cause="type")
    data = bytes(data)  # no-op for bytes; gives memoryview/bytearray the bytes methods
    if not data:
        raise WireError(f"empty {cause} payload", cause=cause)
    return data


def _check_size(height: int, width: int, expected_hw: tuple[int, int] | None) -> None:
    if height <= 0 or width <= 0 or height * width > MAX_IMAGE_PIXELS:
        raise WireError(f"image size {width}x{height} is empty or above {MAX_IMAGE_PIXELS} px", cause="shape")
    if expected_hw is not None and (height, width) != tuple(expected_hw):
        raise WireError(f"image is (h, w) = {(height, width)}, expected {tuple(expected_hw)}", cause="shape")


def _jpeg_header(data: bytes) -> tuple[int, int, int]:
    """(height, width, components) from the first SOF segment; WireError if there is none."""
    i = 2
    while i + 4 <= len(data):
        if data[i] != 0xFF:
            raise WireError(f"corrupt JPEG marker at byte {i}", cause="jpeg")
        marker = data[i + 1]
        if marker == 0xFF:  # fill byte
            i += 1
            continue
        if marker in (0xD8, 0x01) or 0xD0 <= marker <= 0xD7:  # standalone markers
            i += 2
            continue
        if marker in (0xD9, 0xDA):  # end of image / start of scan before any frame header
            break
        (length,) = struct.unpack(">H", data[i + 2 : i + 4])
        if marker in _JPEG_SOF and length >= 8 and i + 10 <= len(data):
            height, width = struct.unpack(">HH", data[i + 5 : i + 9])
            return height, width, data[i + 9]
        if length < 2:
            raise WireError(f"corrupt JPEG segment length at byte {i}", cause="jpeg")
        i += 2 + length
    raise WireError("JPEG has no frame header", cause="jpeg")


def _imdecode(data: bytes, flags: int, cause: str) -> np.ndarray:
    try:
        image = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), flags)
    except cv2.error as exc:
        raise WireError(f"OpenCV could not decode the {cause}: {exc}", cause=cause) from exc
    if image is None:
        raise WireError(f"OpenCV could not decode the {cause}", cause=cause)
    return image


def _describe(a: object) -> str:
    return f"{a.shape} {a.dtype}" if isinstance(a, np.ndarray) else type(a).__name__
