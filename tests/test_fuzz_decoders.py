"""Fuzzing every message decoder: malformed, truncated, oversized, wrong-typed, NaN-laden.

``malformed(cls, rng)`` makes one payload that must be refused for message type ``cls``
(each kind is invalid by construction); the tests drive it with hypothesis (bounded, for
CI) and the long run drives it with a seeded RNG:

    python -m tests.test_fuzz_decoders --per-type 10000 [--seed N]

prints per type how many payloads were refused and by which cause; any exception other
than ``WireError`` (a crash in a service) fails the run.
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

KINDS = ("bytes", "truncated", "schema", "version", "envelope", "header", "missing", "extra",
         "wrong_type", "nan", "long_text", "bad_array", "nested", "oversize")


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
        env["v"] = rng.choice([cls.VERSION + rng.randint(1, 5), cls.VERSION - rng.randint(1, 5), str(cls.VERSION), True, 1.0 * cls.VERSION])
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
        body[f.name] = rng.choice([
            msgpack.ExtType(1, msgpack.packb(["|O8", [1], b"\x00" * 8])),    # objects: never
            msgpack.ExtType(1, msgpack.packb(["<f8", [3], b"\x00" * 7])),   # shape vs bytes
            msgpack.ExtType(1, msgpack.packb(["<f8", [-1], b""])),          # negative shape
            msgpack.ExtType(1, b"\xc1garbage"),                             # corrupt extension
            msgpack.ExtType(9, b"\x00"),                                    # unknown extension
            np.zeros((*body[f.name].shape, 1)),                             # one dimension too many
        ])
    elif kind == "nested":
        target = pick[0].name if pick is not None else "b"
        (body if pick is not None else env)[target] = _nested(rng.choice([10, 500, 1000, 1020]))  # msgpack packs <= 1024 deep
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
    st.none() | st.booleans() | st.integers(-(2**63), 2**64 - 1) | st.floats() | st.text(max_size=20) | st.binary(max_size=20),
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
@given(codec=st.sampled_from(sorted(_IMAGES)), cut=st.integers(0, 10_000),
       flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=8))
def test_truncated_or_corrupt_images_are_refused_or_decode_to_the_right_size(codec: str, cut: int,
                                                                          flips: list[tuple[int, int]]) -> None:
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
    return [encoder.encode(np.dstack([(x * 4 + i * 8) % 256, (y * 5) % 256, (x + y) % 256]).astype(np.uint8)).data
            for i in range(4)]


_H264 = _h264_stream()


@settings(max_examples=300, deadline=None)
@given(which=st.integers(0, 3), cut=st.integers(0, 10_000),
       flips=st.lists(st.tuples(st.integers(0, 10_000), st.integers(1, 255)), max_size=8),
       hostile=st.one_of(st.none(), st.binary(max_size=512)))
def test_truncated_corrupt_or_hostile_h264_is_refused_or_decodes_to_the_right_size(
        which: int, cut: int, flips: list[tuple[int, int]], hostile: bytes | None) -> None:
    """One access unit of a keyframe + 3 P-frames stream is cut, has bytes flipped, or is
    replaced by arbitrary bytes (behind a start code): every message is refused with a
    cause (WireError) or decodes to a whole picture of the camera's size; nothing else.
    H.264 has no checksum, so a flip may leave a valid picture, as in PNG or zstd."""
    decoder = H264Decoder(_H264_HW)
    for seq, original in enumerate(_H264, start=1):
        data = bytearray(original)
        if seq - 1 == which:
            data = bytearray(b"\x00\x00\x00\x01" + hostile) if hostile is not None else data[: max(0, len(data) - cut % (len(data) + 1))]
            for at, xor in flips:
                if data:
                    data[at % len(data)] ^= xor
        try:
            picture = decoder.decode(bytes(data), seq=seq)
        except WireError as exc:
            assert exc.cause
            continue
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
    report["total"] = sum(t["refused"] for t in report["types"].values())
    report["duration_s"] = round(time.monotonic() - start, 1)
    return report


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
