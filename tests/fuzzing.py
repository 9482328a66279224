"""Hypothesis helpers shared by the fuzz tests: well-typed, hostile messages and the wire.

``typed(cls)`` makes messages of ``cls`` whose every field has its declared wire type but
any value (ranges not respected: huge, negative, empty, unknown words); ``over_the_wire``
puts one through the real encode/decode, as the receiving service would get it.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any

import numpy as np
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.errors import WireError
from common.messages import Message, decode, encode

__all__ = ["WORDS", "floats", "strip_optional", "field_strategy", "typed", "over_the_wire"]

WORDS = ["", "open", "close", "follow", "cancel", "x" * 64, "é☃"]
floats = st.one_of(
    st.floats(-3.0, 3.0),  # often inside the limits, so commands are accepted and run
    st.floats(allow_nan=False, allow_infinity=False),
    st.sampled_from([0.0, -0.0, 1e-300, 1e300, -1e300, 5.0, -5.0, 60_000.0, 1e9]),
)
_integers = st.integers(-(2**63) + 1, 2**63 - 1)


def strip_optional(hint: Any) -> Any:
    """``X`` for ``X | None`` (and ``Optional[X]``); any other hint as it is."""
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    return args[0] if typing.get_origin(hint) in (typing.Union, types.UnionType) else hint


def field_strategy(f: dataclasses.Field, hint: Any) -> st.SearchStrategy:
    """Values of the wire type of message field ``f`` (declared type ``hint``)."""
    hint = strip_optional(hint)
    if hint is float:
        return floats
    if hint is int:
        return _integers
    if hint is bool:
        return st.booleans()
    if hint is str:
        return st.one_of(st.sampled_from(WORDS), st.text(max_size=f.metadata.get("max_len", 256)))
    if hint is np.ndarray:
        shape = st.tuples(*(st.integers(0, 12) if n is None else st.just(n) for n in f.metadata["shape"]))
        return hnp.arrays(f.metadata["dtype"], shape, elements=floats if f.metadata["dtype"].kind == "f" else None)
    if typing.get_origin(hint) is list:
        (item,) = typing.get_args(hint)
        if item is int:
            return st.lists(st.one_of(st.integers(-3, 20), _integers), max_size=20)
        if item is str:
            return st.lists(st.one_of(st.sampled_from(WORDS), st.text(max_size=64)), max_size=8)
    raise TypeError(f"no strategy for {hint}")


def typed(cls: type[Message]) -> st.SearchStrategy[Message]:
    """Messages of ``cls`` with any well-typed values (ranges not respected)."""
    hints = typing.get_type_hints(cls)
    fields = {
        f.name: field_strategy(f, hints[f.name]) for f in dataclasses.fields(cls) if f.name not in ("stamp_ns", "seq")
    }
    return st.builds(cls, **fields)


def over_the_wire(msg: Message) -> Message | None:
    """What the receiver would get: the decoded message, or None if the decoder refuses it."""
    try:
        return decode(encode(msg), type(msg))
    except WireError:
        return None
