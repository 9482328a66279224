"""Typed configuration from plain settings tables: one strict conversion."""

from __future__ import annotations

from dataclasses import dataclass, field

import pytest

from common.settings import from_settings
from remote_site.base import BaseConfig
from remote_site.base_limits import BaseLimits
from remote_site.mecanum import MecanumGeometry


@dataclass(frozen=True)
class Inner:
    gain: float = 1.0
    name: str = "inner"


@dataclass(frozen=True)
class Wheel:
    radius_m: float = 0.05
    count: int = 4


@dataclass(frozen=True)
class Outer:
    rate_hz: float = 100.0
    retries: int = 3
    enabled: bool = True
    label: str = "x"
    inner: Inner = field(default_factory=Inner)
    offsets: tuple[float, ...] = ()
    names: tuple[str, ...] = ()
    wheels: tuple[Wheel, ...] = ()


def test_empty_settings_give_the_defaults() -> None:
    assert from_settings(Outer, {}) == Outer()


def test_plain_fields_are_set() -> None:
    cfg = from_settings(Outer, {"rate_hz": 50.5, "retries": 7, "enabled": False, "label": "main"})
    assert cfg == Outer(rate_hz=50.5, retries=7, enabled=False, label="main")


def test_ints_become_floats_for_float_fields() -> None:
    cfg = from_settings(Outer, {"rate_hz": 30})
    assert cfg.rate_hz == 30.0
    assert type(cfg.rate_hz) is float
    inner = from_settings(Outer, {"inner": {"gain": 2}}).inner
    assert type(inner.gain) is float and inner.gain == 2.0


def test_nested_tables_become_nested_dataclasses() -> None:
    cfg = from_settings(Outer, {"inner": {"gain": 0.5, "name": "deep"}})
    assert isinstance(cfg.inner, Inner)
    assert cfg.inner == Inner(gain=0.5, name="deep")
    assert from_settings(Outer, {"inner": {}}).inner == Inner()


def test_lists_become_tuples_with_converted_items() -> None:
    cfg = from_settings(Outer, {"offsets": [1, 2.5, -3], "names": ["a", "b"]})
    assert cfg.offsets == (1.0, 2.5, -3.0)
    assert isinstance(cfg.offsets, tuple)
    assert all(type(v) is float for v in cfg.offsets)
    assert cfg.names == ("a", "b")
    assert from_settings(Outer, {"offsets": []}).offsets == ()
    assert from_settings(Outer, {"offsets": (1.5,)}).offsets == (1.5,)


def test_lists_of_tables_become_tuples_of_dataclasses() -> None:
    cfg = from_settings(Outer, {"wheels": [{"radius_m": 1}, {"count": 3}]})
    assert cfg.wheels == (Wheel(radius_m=1.0), Wheel(count=3))
    assert type(cfg.wheels[0].radius_m) is float


def test_unknown_keys_are_rejected_naming_them_and_the_known_ones() -> None:
    with pytest.raises(ValueError, match="unknown") as info:
        from_settings(Outer, {"rate_hz": 1.0, "rate_hz_typo": 2.0, "zzz": 1})
    message = str(info.value)
    assert "Outer" in message and "rate_hz_typo" in message and "zzz" in message
    assert "retries" in message  # the known keys are listed


def test_unknown_keys_in_nested_tables_are_rejected() -> None:
    with pytest.raises(ValueError, match="gian"):
        from_settings(Outer, {"inner": {"gian": 1.0}})
    with pytest.raises(ValueError, match="spokes"):
        from_settings(Outer, {"wheels": [{"spokes": 12}]})


@pytest.mark.parametrize(
    ("name", "value"),
    [
        ("rate_hz", "fast"),
        ("rate_hz", True),
        ("rate_hz", None),
        ("rate_hz", [1.0]),
        ("retries", 3.0),
        ("retries", True),
        ("retries", "3"),
        ("enabled", 1),
        ("enabled", "true"),
        ("enabled", 1.0),
        ("label", 5),
        ("label", None),
        ("label", ["x"]),
        ("offsets", 1.0),
        ("offsets", "1,2"),
        ("offsets", {"a": 1}),
        ("offsets", [1.0, "2"]),
        ("offsets", [True]),
        ("names", [1]),
        ("names", "ab"),
    ],
    ids=repr,
)
def test_wrong_types_are_rejected_naming_the_field(name: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"Outer\.{name}\b"):
        from_settings(Outer, {name: value})


def test_wrong_types_in_nested_tables_name_the_nested_field() -> None:
    with pytest.raises(ValueError, match=r"Inner\.gain"):
        from_settings(Outer, {"inner": {"gain": "high"}})
    with pytest.raises(ValueError, match=r"Wheel\.count"):
        from_settings(Outer, {"wheels": [{"count": 2.5}]})


@pytest.mark.parametrize("value", [0.5, "fast", [1, 2], None], ids=repr)
def test_non_table_values_for_dataclass_fields_are_rejected(value: object) -> None:
    with pytest.raises(ValueError, match="inner"):
        from_settings(Outer, {"inner": value})


def test_the_base_service_config() -> None:
    cfg = from_settings(
        BaseConfig,
        {
            "rate_hz": 50,
            "cmd_vel_timeout_ms": 300,
            "limits": {"max_linear_m_s": 0.5},
            "geometry": {"wheel_radius_m": 0.05},
        },
    )
    assert cfg.rate_hz == 50.0 and type(cfg.rate_hz) is float
    assert cfg.limits == BaseLimits(max_linear_m_s=0.5)
    assert cfg.geometry == MecanumGeometry(wheel_radius_m=0.05)
    with pytest.raises(ValueError, match="max_linear"):
        from_settings(BaseConfig, {"limits": {"max_linear": 0.5}})
    with pytest.raises(ValueError, match=r"BaseLimits\.max_angular_rad_s"):
        from_settings(BaseConfig, {"limits": {"max_angular_rad_s": "1"}})


def test_dataclass_validation_still_runs() -> None:
    with pytest.raises(ValueError, match="positive"):
        from_settings(BaseConfig, {"rate_hz": 0})
    with pytest.raises(ValueError, match="positive"):
        from_settings(BaseConfig, {"limits": {"max_linear_m_s": -1}})


def test_input_table_is_not_modified() -> None:
    table = {"offsets": [1, 2], "inner": {"gain": 3}}
    from_settings(Outer, table)
    assert table == {"offsets": [1, 2], "inner": {"gain": 3}}
