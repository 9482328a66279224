"""Fuzzing every message decoder: malformed, truncated, oversized, wrong-typed, NaN-laden.

``malformed(cls, rng)`` makes one payload that must be refused for message type ``cls``
(each kind is invalid by construction); the tests drive it with hypothesis (bounded, for
CI) and the long run drives it with a seeded RNG:

    python -m tests.unit.common.test_fuzz_decoders --per-type 10000 [--seed N]

prints per type how many payloads were refused and by which cause, then the same for the
image payloads behind them (zstd and PNG depth, JPEG, an H.264 stream: cut, flipped,
hostile headers); any exception other than ``WireError`` (a crash in a service) fails the run.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import random
import sys
import time
import typing
from collections import Counter
from typing import Any

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import messages
from common.codec import pack
from common.errors import WireError
from common.image_codec import decode_color_jpeg, decode_depth, encode_color_jpeg, encode_depth
from common.messages import Message, decode
from common.video_codec import H264Decoder, H264Encoder
from tests.fuzzing import strip_optional as _strip_optional

KINDS = (
    "bytes",
    "truncated",
    "schema",
    "version",
    "envelope",
    "header",
    "missing",
    "extra",
    "wrong_type",
    "nan",
    "long_text",
    "bad_array",
    "nested",
    "oversize",
)


def message_types() -> list[type[Message]]:
    """Every concrete message type in common.messages (new ones are fuzzed automatically)."""
    found, todo = [], list(Message.__subclasses__())
    while todo:
        cls = todo.pop()
        todo.extend(cls.__subclasses__())
        if cls.SCHEMA and cls.__module__ == messages.__name__:
            found.append(cls)
    return sorted(found, key=lambda c: c.SCHEMA)


def _fields(cls: type[Message]) -> list[tuple[dataclasses.Field, Any]]:
    hints = typing.get_type_hints(cls)
    return [(f, _strip_optional(hints[f.name])) for f in dataclasses.fields(cls) if f.name not in ("stamp_ns", "seq")]


def _plain(f: dataclasses.Field, hint: Any) -> Any:
    """A value of the field's wire type (not necessarily in range)."""
    if hint is np.ndarray:
        shape = tuple(2 if n is None else n for n in f.metadata["shape"])
        return np.zeros(shape, dtype=f.metadata["dtype"])
    origin = typing.get_origin(hint)
    return {bool: False, int: 0, float: 0.0, str: "", bytes: b""}.get(hint, [] if origin is list else {})


def _envelope(cls: type[Message], body: dict[str, Any]) -> dict[str, Any]:
    return {"schema": cls.SCHEMA, "v": cls.VERSION, "t": time.time_ns(), "n": 1, "b": body}


def _nested(depth: int) -> Any:
    value: Any = []
    for _ in range(depth):
        value = [value]
    return value


def malformed(cls: type[Message], rng: random.Random, kind: str | None = None) -> tuple[str, bytes]:
    """(kind, payload): one payload ``decode(payload, cls)`` must refuse."""
    kind = kind or rng.choice(KINDS)
    fields = _fields(cls)
    body = {f.name: _plain(f, hint) for f, hint in fields}
    env = _envelope(cls, body)
    pick = rng.choice(fields) if fields else None
    if kind == "bytes":
        return kind, rng.randbytes(rng.randint(0, 512))
    if kind == "truncated":
        data = pack(env)
        return kind, data[: rng.randrange(len(data))]
    if kind == "schema":
        env["schema"] = rng.choice([cls.SCHEMA + "x", "", "farside.Other", 7, None])
    elif kind == "version":
        env["v"] = rng.choice(
            [
                cls.VERSION + rng.randint(1, 5),
                cls.VERSION - rng.randint(1, 5),
                str(cls.VERSION),
                True,
                1.0 * cls.VERSION,
            ]
        )
        if env["v"] == cls.VERSION and type(env["v"]) is int:  # True == 1, 1.0 == 1: the decoder must not be fooled
            env["v"] = -1
    elif kind == "envelope":
        choice = rng.randrange(3)
        if choice == 0:
            return kind, pack(rng.choice([[cls.SCHEMA, cls.VERSION, body], 42, "farside", None, b"\x00" * 8]))
        env.pop(rng.choice(list(env))) if choice == 1 else env.__setitem__("extra", 1)
    elif kind == "header":
        env[rng.choice(["t", "n"])] = rng.choice([-1, "now", 1.5, True, None, 2**64 - 1])
    elif kind == "missing" and pick is not None:
        body.pop(pick[0].name)
    elif kind == "wrong_type" and pick is not None:
        body[pick[0].name] = rng.choice(_wrong_values(pick[1], optional=_optional(cls, pick[0].name)))
    elif kind == "nan" and any(_finite_float(f, h) for f, h in fields):
        f, hint = rng.choice([(f, h) for f, h in fields if _finite_float(f, h)])
        bad = rng.choice([float("nan"), float("inf"), float("-inf")])
        if hint is float:
            body[f.name] = bad
        else:
            arr = body[f.name].copy()
            arr.flat[rng.randrange(arr.size)] = bad
            body[f.name] = arr
    elif kind == "long_text" and any(h is str for _f, h in fields):
        f = rng.choice([f for f, h in fields if h is str])
        body[f.name] = "a" * (f.metadata.get("max_len", 256) + rng.randint(1, 300))
    elif kind == "bad_array" and any(h is np.ndarray for _f, h in fields):
        f = rng.choice([f for f, h in fields if h is np.ndarray])
        body[f.name] = rng.choice(
            [
                msgpack.ExtType(1, msgpack.packb(["|O8", [1], b"\x00" * 8])),  # objects: never
                msgpack.ExtType(1, msgpack.packb(["<f8", [3], b"\x00" * 7])),  # shape vs bytes
                msgpack.ExtType(1, msgpack.packb(["<f8", [-1], b""])),  # negative shape
                msgpack.ExtType(1, b"\xc1garbage"),  # corrupt extension
                msgpack.ExtType(9, b"\x00"),  # unknown extension
                np.zeros((*body[f.name].shape, 1)),  # one dimension too many
            ]
        )
    elif kind == "nested":
        target = pick[0].name if pick is not None else "b"
        (body if pick is not None else env)[target] = _nested(
            rng.choice([10, 500, 1000, 1020])
        )  # msgpack packs <= 1024 deep
    elif kind == "oversize":
        return kind, b"\x00" * (cls.MAX_BYTES + 1 + rng.randint(0, 1024))
    else:  # the kind does not apply to this type (no such field): a wrong schema instead
        kind, env["schema"] = "schema", cls.SCHEMA + ".not"
    return kind, pack(env)


def _wrong_values(hint: Any, *, optional: bool) -> list[Any]:
    """Values of another wire type than ``hint`` (None only where the field is not optional)."""
    if hint is str:
        return [12345, b"bytes", ["a"]] + ([] if optional else [None])
    if typing.get_origin(hint) is list:
        return ["x", {"k": 1}, b"\x00"]
    if hint is bytes:
        return ["x", [1, "a"], 7] + ([] if optional else [None])
    return ["x", [1, "a"], b"\x00"] + ([] if optional else [None])


def _optional(cls: type[Message], name: str) -> bool:
    return type(None) in typing.get_args(typing.get_type_hints(cls)[name])


def _finite_float(f: dataclasses.Field, hint: Any) -> bool:
    if hint is float:
        return True
    return hint is np.ndarray and f.metadata["finite"] and f.metadata["dtype"].kind == "f"


def refusal(cls: type[Message], payload: bytes) -> WireError:
    """The WireError ``decode`` raises; anything else (or acceptance) fails the caller."""
    try:
        decode(payload, cls)
    except WireError as exc:
        assert exc.cause and str(exc), "a refusal must say why"
        return exc
    raise AssertionError(f"{cls.SCHEMA}: a malformed payload was accepted: {payload[:80]!r}")


TYPES = message_types()


def test_every_message_type_is_fuzzed() -> None:
    assert len(TYPES) >= 25 and messages.JointTarget in TYPES and messages.Twist in TYPES


@pytest.mark.parametrize("cls", TYPES, ids=lambda c: c.SCHEMA)
@pytest.mark.parametrize("kind", KINDS)
def test_each_kind_is_refused(cls: type[Message], kind: str) -> None:
    _, payload = malformed(cls, random.Random(f"{cls.SCHEMA}/{kind}"), kind)
    refusal(cls, payload)


@settings(max_examples=300, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(cls=st.sampled_from(TYPES), rng=st.randoms(use_true_random=False))
def test_malformed_messages_are_refused(cls: type[Message], rng: random.Random) -> None:
    _, payload = malformed(cls, rng)
    refusal(cls, payload)


_plain_data = st.recursive(
    st.none()
    | st.booleans()
    | st.integers(-(2**63), 2**64 - 1)
    | st.floats()
    | st.text(max_size=20)
    | st.binary(max_size=20),
    lambda inner: st.lists(inner, max_size=5) | st.dictionaries(st.text(max_size=8), inner, max_size=5),
    max_leaves=30,
)


@settings(max_examples=300, deadline=None)
@given(cls=st.sampled_from(TYPES), data=_plain_data)
def test_arbitrary_msgpack_never_crashes_a_decoder(cls: type[Message], data: Any) -> None:
    payload = msgpack.packb(data, use_bin_type=True)
    refusal(cls, payload)


@settings(max_examples=300, deadline=None)
@given(cls=st.sampled_from(TYPES), payload=st.binary(max_size=256))
def test_arbitrary_bytes_never_crash_a_decoder(cls: type[Message], payload: bytes) -> None:
    refusal(cls, payload)


# --- image payloads inside valid messages: the decoders behind the message decoder ------

_HW = (48, 64)
_DEPTH = np.random.default_rng(5).integers(300, 4000, size=_HW, dtype=np.uint16)
_IMAGES = {
    "zstd": encode_depth(_DEPTH, "zstd"),
    "png": encode_depth(_DEPTH, "png"),
    "jpeg": encode_color_jpeg(np.dstack([_DEPTH.astype(np.uint8)] * 3)),
}


def _decode_image(codec: str, data: bytes) -> np.ndarray:
    if codec == "jpeg":
        return decode_color_jpeg(data, _HW)
    return decode_depth(data, codec, _HW)


@settings(max_examples=300, deadline=None)
@given(
    codec=st.sampled_from(sorted(_IMAGES)),
    cut=st.integers(0, 10_000),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=8),
)
def test_truncated_or_corrupt_images_are_refused_or_decode_to_the_right_size(
    codec: str, cut: int, flips: list[tuple[int, int]]
) -> None:
    """A corrupt image never crashes a decoder: it is refused with a cause (WireError), or,
    if the damage leaves a well-formed image (a flipped bit in compressed pixels may), it
    decodes to an image of the camera's size; never anything else."""
    data = bytearray(_IMAGES[codec][: max(0, len(_IMAGES[codec]) - cut % (len(_IMAGES[codec]) + 1))])
    for at, xor in flips:
        if data:
            data[at % len(data)] ^= xor
    try:
        image = _decode_image(codec, bytes(data))
    except WireError as exc:
        assert exc.cause
        return
    assert image.shape[:2] == _HW


# --- H.264: a stateful decoder, damaged anywhere in a short stream -----------------------

_H264_HW = (48, 64)


def _h264_stream() -> list[bytes]:
    y, x = np.mgrid[0 : _H264_HW[0], 0 : _H264_HW[1]]
    encoder = H264Encoder(_H264_HW[1], _H264_HW[0], fps=30, bitrate_kbps=500, keyframe_interval_s=3600)
    return [
        encoder.encode(np.dstack([(x * 4 + i * 8) % 256, (y * 5) % 256, (x + y) % 256]).astype(np.uint8)).data
        for i in range(4)
    ]


_H264 = _h264_stream()


@settings(max_examples=300, deadline=None)
@given(
    which=st.integers(0, 3),
    cut=st.integers(0, 10_000),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=8),
    hostile=st.one_of(st.none(), st.binary(max_size=512)),
)
def test_truncated_corrupt_or_hostile_h264_is_refused_or_decodes_to_the_right_size(
    which: int, cut: int, flips: list[tuple[int, int]], hostile: bytes | None
) -> None:
    """One access unit of a keyframe + 3 P-frames stream is cut, has bytes flipped, or is
    replaced by arbitrary bytes (behind a start code): every message is refused with a
    cause (WireError) or decodes to a whole picture of the camera's size; nothing else.
    H.264 has no checksum, so a flip may leave a valid picture, as in PNG or zstd."""
    decoder = H264Decoder(_H264_HW)
    for seq, original in enumerate(_H264, start=1):
        data = bytearray(original)
        if seq - 1 == which:
            data = (
                bytearray(b"\x00\x00\x00\x01" + hostile)
                if hostile is not None
                else data[: max(0, len(data) - cut % (len(data) + 1))]
            )
            for at, xor in flips:
                if data:
                    data[at % len(data)] ^= xor
        try:
            picture = decoder.decode(bytes(data), seq=seq)
        except WireError as exc:
            assert exc.cause
            continue
        assert (picture.height, picture.width) == _H264_HW


# --- hostile Blosc2/zstd depth: headers that pass the size check and reach the library ----

_ZSTD = _IMAGES["zstd"]
_ZSTD_ZEROS = encode_depth(np.zeros(_HW, np.uint16), "zstd")  # a 32-byte Blosc2 "zeros" special chunk


def _hostile_zstd(base: bytes, header: bytes, at: int, flips: list[tuple[int, int]]) -> bytes:
    """``base`` with bytes of its 32-byte header replaced from ``at`` by ``header`` and its
    body flipped, keeping the sizes our check compares (typesize, nbytes, cbytes) true, so
    the damage reaches Blosc2 itself."""
    data = bytearray(base)
    for i, value in enumerate(header):
        if at + i < min(32, len(data)) and not 3 <= at + i < 8 and not 12 <= at + i < 16:
            data[at + i] = value
    for pos, xor in flips:
        if len(data) > 32:
            data[32 + pos % (len(data) - 32)] ^= xor
    return bytes(data)


@settings(max_examples=300, deadline=None)
@given(
    zeros=st.booleans(),
    header=st.binary(min_size=1, max_size=32),
    at=st.integers(0, 31),
    flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=4),
)
def test_hostile_zstd_depth_headers_are_refused_or_decode_to_the_right_size(
    zeros: bool, header: bytes, at: int, flips: list[tuple[int, int]]
) -> None:
    data = _hostile_zstd(_ZSTD_ZEROS if zeros else _ZSTD, header, at, flips)
    try:
        image = decode_depth(data, "zstd", _HW)
    except WireError as exc:
        assert exc.cause == "zstd" and str(exc)
        return
    assert image.shape == _HW and image.dtype == np.uint16


@pytest.mark.parametrize("special", [2, 3, 4, 5, 6, 7])
def test_a_blosc2_special_chunk_other_than_zeros_is_refused(special: int) -> None:
    """ "uninit" (4) decodes, in Blosc2, to whatever memory the receiver had: never depth."""
    data = bytearray(_ZSTD_ZEROS)
    data[31] = (data[31] & 0x8F) | (special << 4)
    with pytest.raises(WireError, match="special chunk|does not decode") as exc:
        decode_depth(bytes(data), "zstd", _HW)
    assert exc.value.cause == "zstd"
    assert not decode_depth(_ZSTD_ZEROS, "zstd", _HW).any()  # the camera's all-zero depth still decodes


@pytest.mark.parametrize("claim", ["nbytes", "typesize", "cbytes"])
def test_a_zstd_header_that_lies_about_its_sizes_is_refused_before_decompression(claim: str) -> None:
    """A small payload claiming a huge image (a decompression bomb) never reaches Blosc2."""
    data = bytearray(_ZSTD)
    at, value = {"nbytes": (4, 2**31 - 1), "typesize": (3, 1), "cbytes": (12, len(_ZSTD) + 1)}[claim]
    if claim == "typesize":
        data[3] = value
    else:
        data[at : at + 4] = value.to_bytes(4, "little")
    with pytest.raises(WireError, match="header says") as exc:
        decode_depth(bytes(data), "zstd", _HW)
    assert exc.value.cause == "zstd"


# --- hostile H.264: well-formed pieces in the wrong place --------------------------------


def _h264_other_size() -> bytes:
    h, w = _H264_HW[0] + 16, _H264_HW[1] + 16
    return H264Encoder(w, h, fps=30, bitrate_kbps=500).encode(np.zeros((h, w, 3), np.uint8)).data


def _parameter_sets_only(keyframe: bytes) -> bytes:
    """The SPS and PPS NAL units of a keyframe, without its slice (a picture of nothing)."""
    starts = [i for i in range(len(keyframe) - 3) if keyframe[i : i + 3] == b"\x00\x00\x01"]
    slice_at = next(i for i in starts if keyframe[i + 3] & 0x1F == 5)
    return keyframe[:slice_at]


_HOSTILE_H264 = {  # the messages (seq, payload) a hostile or broken sender could produce
    "two_access_units": [(1, _H264[0] + _H264[1])],
    "p_frame_first": [(1, _H264[1]), (2, _H264[2])],
    "parameter_sets_only": [(1, _parameter_sets_only(_H264[0]))],
    "other_size_keyframe_mid_stream": [(1, _H264[0]), (2, _h264_other_size())],
    "replayed_seq": [(1, _H264[0]), (2, _H264[1]), (2, _H264[1]), (3, _H264[2])],
    "seq_from_the_past": [(5, _H264[0]), (6, _H264[1]), (1, _H264[2])],
    "start_codes_only": [(1, b"\x00\x00\x00\x01" * 1000)],
    "forbidden_nal_bit": [(1, bytes(b ^ 0x80 if i == 4 else b for i, b in enumerate(_H264[0])))],
    "huge_sei": [(1, b"\x00\x00\x00\x01\x06\x05" + b"\xff" * 4000 + b"\x00" + _H264[0])],
}


@pytest.mark.parametrize("case", sorted(_HOSTILE_H264))
def test_hostile_h264_is_refused_with_a_cause_and_the_decoder_recovers_at_the_next_keyframe(case: str) -> None:
    decoder = H264Decoder(_H264_HW)
    refused = []
    for seq, payload in _HOSTILE_H264[case]:
        try:
            picture = decoder.decode(payload, seq=seq)
        except WireError as exc:
            assert exc.cause in ("h264", "keyframe", "corrupt", "shape"), exc.cause
            refused.append(exc.cause)
            continue
        assert (picture.height, picture.width) == _H264_HW
    if case not in ("huge_sei",):  # an SEI in front of a whole keyframe is a valid access unit
        assert refused, f"{case}: nothing refused"
    last = _HOSTILE_H264[case][-1][0]
    picture = decoder.decode(_H264[0], seq=last + 1)  # a keyframe: the stream is whole again
    assert (picture.height, picture.width) == _H264_HW


def long_run(per_type: int, seed: int) -> dict[str, Any]:
    """Fuzz every decoder ``per_type`` times; the counts by cause, and any crash."""
    rng = random.Random(seed)
    report: dict[str, Any] = {"per_type": per_type, "seed": seed, "types": {}, "crashes": 0}
    start = time.monotonic()
    for cls in TYPES:
        causes: Counter[str] = Counter()
        for _ in range(per_type):
            _kind, payload = malformed(cls, rng)
            try:
                causes[refusal(cls, payload).cause] += 1
            except Exception as exc:  # a crash or an acceptance: both are failures of the run
                report["crashes"] += 1
                report.setdefault("first_crashes", []).append(f"{cls.SCHEMA}: {type(exc).__name__}: {exc}"[:300])
        report["types"][cls.SCHEMA] = {"refused": sum(causes.values()), "by_cause": dict(causes)}
    report["images"] = _images_long_run(per_type, rng, report)
    report["total"] = sum(t["refused"] for t in report["types"].values())
    report["duration_s"] = round(time.monotonic() - start, 1)
    return report


def _damaged(data: bytes, rng: random.Random) -> bytes:
    """Cut, flipped, or replaced by arbitrary bytes behind a start code."""
    choice = rng.randrange(3)
    if choice == 0:
        return data[: rng.randrange(len(data) + 1)]
    if choice == 1:
        out = bytearray(data)
        for _ in range(rng.randint(1, 8)):
            out[rng.randrange(len(out))] ^= rng.randint(1, 255)
        return bytes(out)
    return b"\x00\x00\x00\x01" + rng.randbytes(rng.randint(0, 512))


def _images_long_run(per_type: int, rng: random.Random, report: dict[str, Any]) -> dict[str, Any]:
    """Each image codec ``per_type`` times: refused (by cause) or decoded to the right size."""
    out: dict[str, Any] = {}

    def one(codec: str) -> str:
        if codec == "zstd hostile header":
            data = _hostile_zstd(
                rng.choice([_ZSTD, _ZSTD_ZEROS]),
                rng.randbytes(rng.randint(1, 32)),
                rng.randrange(32),
                [(rng.randrange(10_000), rng.randint(1, 255)) for _ in range(rng.randint(0, 4))],
            )
            image = decode_depth(data, "zstd", _HW)
            return "decoded" if image.shape == _HW else "WRONG SIZE"
        if codec == "h264":
            decoder, which = H264Decoder(_H264_HW), rng.randrange(len(_H264))
            causes = []
            for seq, original in enumerate(_H264, start=1):
                try:
                    picture = decoder.decode(_damaged(original, rng) if seq - 1 == which else original, seq=seq)
                    causes.append("decoded" if (picture.height, picture.width) == _H264_HW else "WRONG SIZE")
                except WireError as exc:
                    causes.append(exc.cause)
            return "WRONG SIZE" if "WRONG SIZE" in causes else next((c for c in causes if c != "decoded"), "decoded")
        image = _decode_image(codec, _damaged(_IMAGES[codec], rng))
        return "decoded" if image.shape[:2] == _HW else "WRONG SIZE"

    for codec in (*sorted(_IMAGES), "zstd hostile header", "h264"):
        causes: Counter[str] = Counter()
        for _ in range(per_type):
            try:
                causes[one(codec)] += 1
            except WireError as exc:
                causes[exc.cause] += 1
            except Exception as exc:  # a crash: a failure of the run
                report["crashes"] += 1
                report.setdefault("first_crashes", []).append(f"{codec}: {type(exc).__name__}: {exc}"[:300])
        report["crashes"] += causes.pop("WRONG SIZE", 0)
        out[codec] = dict(causes)
    return out


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description="long fuzz run of every farside message decoder")
    parser.add_argument("--per-type", type=int, default=10_000)
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    report = long_run(args.per_type, args.seed)
    print(json.dumps(report, indent=2))
    return 0 if report["crashes"] == 0 else 1


if __name__ == "__main__":
    sys.exit(main())
