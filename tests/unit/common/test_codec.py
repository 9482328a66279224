"""The wire codec: msgpack with numpy arrays as a restricted extension type.

Everything that arrives from the network goes through ``common.codec.unpack`` first, so
the contract tested here is strict: well-formed data round-trips exactly, and anything
malformed raises ``WireError`` (never another exception type) with a stable ``cause``.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.codec import ALLOWED_DTYPES, DEFAULT_MAX_BYTES, MAX_ARRAY_DIMS, pack, unpack
from common.errors import WireError

FUZZ = settings(max_examples=200, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])

SHAPES = [(0,), (1,), (7,), (0, 4), (3, 0), (2, 3), (2, 3, 4), (1, 2, 3, 2)]


def _ext(dtype: object, shape: object, raw: object, *, code: int = 1) -> bytes:
    """A payload holding one hand-built array extension."""
    return msgpack.packb(
        msgpack.ExtType(code, msgpack.packb([dtype, shape, raw], use_bin_type=True)), use_bin_type=True
    )


def _sample(dtype: np.dtype, shape: tuple[int, ...], rng: np.random.Generator) -> np.ndarray:
    if dtype.kind == "b":
        return rng.integers(0, 2, size=shape).astype(bool)
    if dtype.kind in "iu":
        info = np.iinfo(dtype)
        return rng.integers(info.min, info.max, size=shape, dtype=dtype, endpoint=True)
    return (rng.standard_normal(size=shape) * 1e3).astype(dtype)


def _wire_error(data: object, **kwargs: object) -> WireError:
    with pytest.raises(WireError) as info:
        unpack(data, **kwargs)
    assert type(info.value) is WireError
    return info.value


# --- round trips ----------------------------------------------------------------------


@pytest.mark.parametrize("dtype_str", sorted(ALLOWED_DTYPES))
@pytest.mark.parametrize("shape", SHAPES, ids=str)
def test_every_allowed_dtype_and_shape_round_trips(dtype_str: str, shape: tuple[int, ...]) -> None:
    dtype = np.dtype(dtype_str)
    original = _sample(dtype, shape, np.random.default_rng(abs(hash((dtype_str, shape))) % 2**32))
    back = unpack(pack(original))
    assert isinstance(back, np.ndarray)
    assert back.dtype == dtype
    assert back.dtype.str == dtype_str
    assert back.shape == shape
    np.testing.assert_array_equal(back, original)


def test_allowed_dtypes_are_plain_little_endian_numbers_and_bool() -> None:
    for dtype_str in ALLOWED_DTYPES:
        dtype = np.dtype(dtype_str)
        assert dtype.kind in "biuf"
        assert dtype.str[0] in "<|"
    assert {"|O", "<c16", "<c8", "|V8", "<f2", ">f8", "<U1", "|S1"}.isdisjoint(ALLOWED_DTYPES)


def test_float_specials_round_trip_bit_exactly() -> None:
    original = np.array([0.0, -0.0, np.inf, -np.inf, np.nan, 5e-324, np.finfo(float).max])
    back = unpack(pack(original))
    assert back.tobytes() == original.tobytes()


def test_zero_dimensional_arrays_keep_their_shape() -> None:
    for dtype_str in sorted(ALLOWED_DTYPES):
        original = np.array(1, dtype=dtype_str)
        back = unpack(pack(original))
        assert back.shape == (), dtype_str
        assert back.dtype.str == dtype_str
        assert back == original


def test_zero_dimensional_arrays_keep_their_value() -> None:
    back = unpack(pack(np.array(3.25)))
    assert isinstance(back, np.ndarray)
    assert back.size == 1
    assert float(back.reshape(())) == 3.25


def test_zero_dimensional_extension_decodes_to_a_0d_array() -> None:
    back = unpack(_ext("<f8", [], np.float64(2.5).tobytes()))
    assert back.shape == ()
    assert float(back) == 2.5


@pytest.mark.parametrize("dtype_str", [">f8", ">f4", ">i4", ">u2", ">i8", ">u8"])
def test_big_endian_arrays_travel_as_little_endian_with_the_same_values(dtype_str: str) -> None:
    original = np.arange(-3, 9).astype(dtype_str) if "u" not in dtype_str else np.arange(12).astype(dtype_str)
    back = unpack(pack(original))
    assert back.dtype.byteorder in "<="
    assert back.dtype.str == "<" + dtype_str[1:]
    np.testing.assert_array_equal(back, original)


def test_non_contiguous_arrays_round_trip() -> None:
    base = np.arange(60, dtype=np.float64).reshape(3, 4, 5)
    for view in (base[:, ::2, 1:], base.T, base[::-1], np.asfortranarray(base)):
        back = unpack(pack(view))
        assert back.shape == view.shape
        np.testing.assert_array_equal(back, view)


def test_nested_plain_data_round_trips() -> None:
    data = {
        "s": "héllo",
        "b": b"\x00\xff",
        "i": -(2**63),
        "u": 2**64 - 1,
        "f": 1.5,
        "t": True,
        "n": None,
        "l": [1, [2, [3, {"x": np.zeros((2, 2), dtype="<i2")}]]],
        "a": np.ones(3, dtype=bool),
    }
    back = unpack(pack(data))
    assert back.keys() == data.keys()
    for key in ("s", "b", "i", "u", "f", "t", "n"):
        assert back[key] == data[key]
        assert type(back[key]) is type(data[key])
    np.testing.assert_array_equal(back["l"][1][1][1]["x"], np.zeros((2, 2), dtype="<i2"))
    assert back["l"][1][1][1]["x"].dtype == np.dtype("<i2")
    np.testing.assert_array_equal(back["a"], np.ones(3, dtype=bool))


def test_tuples_come_back_as_lists() -> None:
    assert unpack(pack((1, (2, 3)))) == [1, [2, 3]]


@pytest.mark.parametrize(
    ("scalar", "expected", "expected_type"),
    [
        (np.float64(1.25), 1.25, float),
        (np.float32(0.5), 0.5, float),
        (np.int64(-7), -7, int),
        (np.uint8(200), 200, int),
        (np.bool_(True), True, bool),
    ],
)
def test_numpy_scalars_become_plain_python_values(scalar: object, expected: object, expected_type: type) -> None:
    back = unpack(pack(scalar))
    assert back == expected
    assert type(back) is expected_type


@given(
    hnp.arrays(
        dtype=st.sampled_from(sorted(ALLOWED_DTYPES)).map(np.dtype),
        shape=hnp.array_shapes(min_dims=1, max_dims=MAX_ARRAY_DIMS, min_side=0, max_side=5),
    )
)
@FUZZ
def test_hypothesis_arrays_round_trip(original: np.ndarray) -> None:
    back = unpack(pack(original))
    assert back.dtype == original.dtype
    assert back.shape == original.shape
    assert back.tobytes() == original.tobytes()


# --- refusing to encode ---------------------------------------------------------------


@pytest.mark.parametrize(
    "array",
    [
        np.array([object(), 1], dtype=object),
        np.array([1, 2], dtype=object),
        np.array([1 + 2j]),
        np.array([1 + 2j], dtype=np.complex64),
        np.array([1.0], dtype=np.float16),
        np.array(["text"]),
        np.array([b"bytes"]),
        np.zeros(2, dtype=[("a", "<f8"), ("b", "<i4")]),
        np.zeros(2, dtype="V8"),
        np.array(["2020-01-01"], dtype="datetime64[D]"),
        np.array([1], dtype="timedelta64[s]"),
    ],
    ids=lambda a: str(a.dtype),
)
def test_arrays_with_forbidden_dtypes_are_not_encoded(array: np.ndarray) -> None:
    with pytest.raises(TypeError, match="cannot go on the wire"):
        pack(array)
    with pytest.raises(TypeError):
        pack({"nested": [array]})


class _Custom:
    pass


@pytest.mark.parametrize(
    "value", [{1, 2}, frozenset(), _Custom(), 1 + 2j, object(), range(3), np.dtype("f8")], ids=repr
)
def test_unsupported_python_types_raise_type_error(value: object) -> None:
    with pytest.raises(TypeError):
        pack(value)
    with pytest.raises(TypeError):
        pack([1, {"k": value}])


# --- decoding garbage -----------------------------------------------------------------


@pytest.mark.parametrize("data", ["text", None, 12, [1, 2], {"a": 1}, np.zeros(3)], ids=repr)
def test_non_bytes_payload_is_a_type_wire_error(data: object) -> None:
    assert _wire_error(data).cause == "type"


@pytest.mark.parametrize("kind", [bytes, bytearray, memoryview])
def test_bytes_like_payloads_are_accepted(kind: type) -> None:
    assert unpack(kind(pack({"x": [1, 2]}))) == {"x": [1, 2]}


def test_empty_payload_is_a_msgpack_error() -> None:
    assert _wire_error(b"").cause == "msgpack"


@pytest.mark.parametrize(
    "data",
    [
        b"\xc1",  # the one never-used msgpack byte
        b"\x92\x01",  # array of 2 with 1 element
        b"\x01\x02",  # trailing data after a complete object
        b"\xa3ab",  # str 3 with 2 bytes
        b"\xa2\xff\xfe",  # invalid UTF-8 string
        b"\x81\x01\x02",  # map with an int key (strict_map_key)
        b"\x81\xc0\x02",  # map with a nil key
        b"\x91" * 100_000 + b"\xc0",  # nesting deeper than the unpacker's stack
        b"\xdb\xff\xff\xff\xff",  # str 32 claiming 4 GiB
        b"\xdd\xff\xff\xff\xff",  # array 32 claiming 4 G elements
    ],
    ids=lambda d: d[:8].hex(),
)
def test_malformed_msgpack_is_a_msgpack_wire_error(data: bytes) -> None:
    assert _wire_error(data).cause == "msgpack"


def test_truncated_valid_payloads_are_rejected() -> None:
    payload = pack({"name": "arm", "q": np.linspace(0, 1, 5), "m": np.eye(3, dtype="<f4"), "ok": True, "n": [1, 2, 3]})
    assert unpack(payload)["name"] == "arm"
    for cut in range(len(payload)):
        err = _wire_error(payload[:cut])
        assert err.cause == "msgpack", cut


@pytest.mark.parametrize("code", [0, 2, 5, 42, 127])
def test_unknown_extension_codes_are_ext_wire_errors(code: int) -> None:
    valid_body = msgpack.packb(["<f8", [1], np.zeros(1).tobytes()], use_bin_type=True)
    data = msgpack.packb({"x": msgpack.ExtType(code, valid_body)}, use_bin_type=True)
    err = _wire_error(data)
    assert err.cause == "ext"
    assert str(code) in str(err)


def test_timestamp_extension_is_rejected_like_every_other_unknown_extension() -> None:
    data = b"\xd6\xff" + b"\x00\x00\x00\x00"  # fixext 4, type -1: a msgpack Timestamp
    assert _wire_error(data).cause == "ext"


@pytest.mark.parametrize(
    "dtype",
    [
        "|O",
        "<c16",
        "<c8",
        "|V8",
        "<f2",
        ">f8",
        ">i4",
        "<U4",
        "|S4",
        "<M8[D]",
        "f8",
        "float64",
        "",
        5,
        None,
        b"<f8",
        ["<f8"],
    ],
    ids=repr,
)
def test_forbidden_dtype_in_extension_is_a_dtype_wire_error(dtype: object) -> None:
    err = _wire_error(_ext(dtype, [1], b"\x00" * 8))
    assert err.cause == "dtype"


def test_object_array_smuggled_as_pickle_is_refused() -> None:
    import pickle

    err = _wire_error(_ext("|O", [1], pickle.dumps([object])))
    assert err.cause == "dtype"


@pytest.mark.parametrize(
    ("dtype", "shape", "nbytes"),
    [
        ("<f8", [3], 23),
        ("<f8", [3], 25),
        ("<f8", [], 0),
        ("<f8", [0], 8),
        ("<i4", [2, 2], 12),
        ("|u1", [4], 0),
        ("|b1", [], 2),
    ],
)
def test_shape_and_byte_count_mismatch_is_a_shape_wire_error(dtype: str, shape: list[int], nbytes: int) -> None:
    err = _wire_error(_ext(dtype, shape, b"\x00" * nbytes))
    assert err.cause == "shape"


@pytest.mark.parametrize(
    "shape",
    [
        [-1],
        [2, -3],
        [-(2**63)],
        [1.0],
        [True],
        ["3"],
        [None],
        [[2]],
        3,
        "3",
        None,
        {"a": 1},
        [1] * (MAX_ARRAY_DIMS + 1),
        [2**63],
        [2**64 - 1],
        [10**9] * 4,
    ],
    ids=repr,
)
def test_bad_shapes_are_shape_wire_errors(shape: object) -> None:
    err = _wire_error(_ext("|u1", shape, b""))
    assert err.cause == "shape"


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62, 4], [2**16] * 4])
def test_shapes_whose_element_count_overflows_int64_are_shape_wire_errors(shape: list[int]) -> None:
    err = _wire_error(_ext("|u1", shape, b""))
    assert err.cause == "shape"


@pytest.mark.parametrize("shape", [[2**32, 2**32], [2**62, 4], [2**16] * 4, [2**40, 2**40, 2**40]])
def test_shapes_whose_element_count_overflows_int64_are_still_wire_errors(shape: list[int]) -> None:
    _wire_error(_ext("|u1", shape, b""))


def test_too_many_dimensions_are_refused_on_decode() -> None:
    assert _wire_error(_ext("<f8", [1] * (MAX_ARRAY_DIMS + 1), b"\x00" * 8)).cause == "shape"
    ok = unpack(_ext("<f8", [1] * MAX_ARRAY_DIMS, b"\x00" * 8))
    assert ok.shape == (1,) * MAX_ARRAY_DIMS


@pytest.mark.parametrize(
    "body",
    [
        b"",
        b"\xc1",
        msgpack.packb(["<f8", [1]]),
        msgpack.packb(["<f8", [1], b"\x00" * 8, "extra"]),
        msgpack.packb(7),
        msgpack.packb(["<f8", [1], b"\x00" * 8]) + b"\x00",  # trailing data
        msgpack.packb(["<f8", [1], b"\x00" * 8])[:-1],  # truncated
    ],
    ids=lambda b: b[:6].hex() or "empty",
)
def test_corrupt_extension_body_is_an_array_wire_error(body: bytes) -> None:
    data = msgpack.packb(msgpack.ExtType(1, body))
    assert _wire_error(data).cause == "array"


@pytest.mark.parametrize("raw", ["\x00" * 8, 0, None, [0] * 8], ids=repr)
def test_array_data_that_is_not_bytes_is_an_array_wire_error(raw: object) -> None:
    data = msgpack.packb(msgpack.ExtType(1, msgpack.packb(["|u1", [8], raw], use_bin_type=False)))
    assert _wire_error(data).cause == "array"


def test_oversize_payload_is_a_size_wire_error_before_parsing() -> None:
    payload = pack(np.zeros(1000))
    assert unpack(payload, max_bytes=len(payload)).shape == (1000,)
    err = _wire_error(payload, max_bytes=len(payload) - 1)
    assert err.cause == "size"
    assert str(len(payload)) in str(err)
    # the limit is checked before parsing: even garbage gets "size", not "msgpack"
    assert _wire_error(b"\xc1" * 100, max_bytes=10).cause == "size"


def test_default_size_limit_applies() -> None:
    assert _wire_error(b"\x00" * (DEFAULT_MAX_BYTES + 1)).cause == "size"


def test_wire_error_is_a_value_error_with_a_cause() -> None:
    err = WireError("boom", cause="shape")
    assert isinstance(err, ValueError)
    assert err.cause == "shape"
    assert str(err) == "boom"
    assert WireError("x").cause == "invalid"


# --- fuzzing --------------------------------------------------------------------------

_KNOWN_CAUSES = {"type", "size", "msgpack", "ext", "array", "dtype", "shape"}


@given(st.binary(max_size=256))
@FUZZ
def test_arbitrary_bytes_decode_or_raise_wire_error(data: bytes) -> None:
    try:
        unpack(data)
    except WireError as err:
        assert err.cause in _KNOWN_CAUSES


@given(
    st.one_of(
        st.binary(max_size=64),
        st.builds(
            lambda d, s, r: msgpack.packb([d, s, r], use_bin_type=True),
            st.one_of(
                st.sampled_from(sorted(ALLOWED_DTYPES) + ["|O", "<c16", "|V8"]),
                st.text(max_size=5),
                st.integers(-(2**63), 2**64 - 1),
            ),
            st.one_of(
                st.lists(st.integers(min_value=-(2**63), max_value=2**64 - 1), max_size=6),
                st.integers(-(2**63), 2**64 - 1),
                st.none(),
            ),
            st.binary(max_size=64),
        ),
    )
)
@FUZZ
def test_arbitrary_array_extension_bodies_decode_or_raise_wire_error(body: bytes) -> None:
    try:
        result = unpack(msgpack.packb(msgpack.ExtType(1, body)))
    except WireError as err:
        assert err.cause in _KNOWN_CAUSES
    else:
        assert isinstance(result, np.ndarray)
        assert result.dtype.str in ALLOWED_DTYPES
        assert result.ndim <= MAX_ARRAY_DIMS
        assert result.nbytes == math.prod(result.shape) * result.dtype.itemsize


@given(st.binary(min_size=1, max_size=200), st.data())
@FUZZ
def test_corrupted_valid_payloads_decode_or_raise_wire_error(noise: bytes, data: st.DataObject) -> None:
    payload = bytearray(pack({"q": np.arange(5.0), "s": "x", "m": [np.eye(2, dtype="<i4"), None]}))
    at = data.draw(st.integers(0, len(payload) - 1))
    payload[at : at + len(noise)] = noise[: len(payload) - at]
    try:
        unpack(bytes(payload))
    except WireError as err:
        assert err.cause in _KNOWN_CAUSES
