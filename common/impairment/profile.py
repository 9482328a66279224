"""What a degraded link does, per direction, and how a user names it.

A profile has one :class:`LinkImpairment` per direction of the site-to-site link:
``to_remote`` (local site → remote site: commands, programs) and ``to_local``
(remote site → local site: video, state). ``parse_profile`` accepts either a named profile
from ``deploy/impairment_profiles.toml`` or an inline spec.

Inline syntax (units are required, case-insensitive)::

    SPEC      := SECTION (";" SECTION)*
    SECTION   := [DIRECTION ":"] BODY        DIRECTION is "to_remote" or "to_local"
    BODY      := NAME | PARAM ("," PARAM)*   (a NAME only in the first, undirected section)
    PARAM     := latency=DURATION            one-way delay added to every chunk
               | jitter=DURATION             spread of that delay (std dev, or half-width)
               | jitter_dist=normal|uniform  shape of the jitter (default normal)
               | loss=PERCENT                segment loss rate (see proxy.py for the model)
               | rate=RATE | rate=unlimited  bandwidth cap
               | seed=INT                    whole profile; first section only
    DURATION  := NUMBER ("us" | "ms" | "s")
    PERCENT   := NUMBER "%"
    RATE      := NUMBER ("kbit" | "mbit" | "gbit")

The first section, if undirected, applies to both directions; directed sections then
override single keys for their direction. Examples::

    lte
    latency=120ms,jitter=30ms,loss=5%,rate=20mbit
    to_remote:latency=50ms;to_local:latency=80ms,rate=5mbit    (unnamed keys are 0/unlimited)
    latency=40ms,seed=7;to_local:rate=5mbit                     (both 40 ms, video capped)
    satellite;to_local:loss=3%                                  (a named profile, overridden)
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from common.paths import DEPLOY_DIR

DEFAULT_PROFILES_FILE = DEPLOY_DIR / "impairment_profiles.toml"
DIRECTIONS = ("to_remote", "to_local")
JITTER_DISTRIBUTIONS = ("normal", "uniform")
MAX_LATENCY_MS = 60_000.0

_DURATION_TO_MS = {"us": 1e-3, "ms": 1.0, "s": 1000.0}
_RATE_TO_MBIT = {"kbit": 1e-3, "mbit": 1.0, "gbit": 1000.0}
_NUMBER_UNIT = re.compile(r"^([0-9]+(?:\.[0-9]*)?|\.[0-9]+)\s*([a-z%]*)$")
_NAME = re.compile(r"^[a-z][a-z0-9_-]*$")
_FILE_KEYS = {"latency_ms", "jitter_ms", "jitter_dist", "loss_pct", "rate_mbit"}


@dataclass(frozen=True)
class LinkImpairment:
    """One direction of the link. Zero everywhere and ``rate_mbit=None`` is a perfect link."""

    latency_ms: float = 0.0
    jitter_ms: float = 0.0  # std dev (normal) or half-width (uniform) of the added delay
    loss_pct: float = 0.0  # per TCP segment, 0 <= loss < 100
    rate_mbit: float | None = None  # None: no bandwidth cap
    jitter_dist: str = "normal"

    def __post_init__(self) -> None:
        _check_number("latency_ms", self.latency_ms, low=0.0, high=MAX_LATENCY_MS)
        _check_number("jitter_ms", self.jitter_ms, low=0.0, high=MAX_LATENCY_MS)
        _check_number("loss_pct", self.loss_pct, low=0.0, high=100.0, high_inclusive=False)
        if self.rate_mbit is not None:
            _check_number("rate_mbit", self.rate_mbit, low=0.0, high=1e6)
            if self.rate_mbit < 0.008:
                raise ValueError(f"rate_mbit must be at least 0.008 (1 kB/s), not {self.rate_mbit!r}")
        if self.jitter_dist not in JITTER_DISTRIBUTIONS:
            raise ValueError(f"jitter_dist must be one of {JITTER_DISTRIBUTIONS}, not {self.jitter_dist!r}")

    @property
    def rate_bytes_per_s(self) -> float | None:
        return None if self.rate_mbit is None else self.rate_mbit * 1e6 / 8

    @property
    def is_perfect(self) -> bool:
        return self.latency_ms == 0 and self.jitter_ms == 0 and self.loss_pct == 0 and self.rate_mbit is None

    def describe(self) -> str:
        parts = [
            f"latency={self.latency_ms:g}ms",
            f"jitter={self.jitter_ms:g}ms",
            f"loss={self.loss_pct:g}%",
            "rate=unlimited" if self.rate_mbit is None else f"rate={self.rate_mbit:g}mbit",
        ]
        if self.jitter_dist != "normal":
            parts.append(f"jitter_dist={self.jitter_dist}")
        return ",".join(parts)


@dataclass(frozen=True)
class ImpairmentProfile:
    """Both directions of the site-to-site link, and the seed of every random draw."""

    name: str
    to_remote: LinkImpairment  # local site -> remote site
    to_local: LinkImpairment  # remote site -> local site
    seed: int = 0

    def __post_init__(self) -> None:
        if not isinstance(self.name, str) or not self.name:
            raise ValueError("an impairment profile needs a non-empty name")
        for direction in DIRECTIONS:
            if not isinstance(getattr(self, direction), LinkImpairment):
                raise ValueError(f"{direction} must be a LinkImpairment, not {getattr(self, direction)!r}")
        if not isinstance(self.seed, int) or isinstance(self.seed, bool):
            raise ValueError(f"seed must be an integer, not {self.seed!r}")

    def direction(self, name: str) -> LinkImpairment:
        if name not in DIRECTIONS:
            raise ValueError(f"direction must be one of {DIRECTIONS}, not {name!r}")
        return getattr(self, name)

    def describe(self) -> str:
        """An inline spec that parses back to this profile."""
        return f"seed={self.seed};to_remote:{self.to_remote.describe()};to_local:{self.to_local.describe()}"

    def to_dict(self) -> dict[str, Any]:
        return {"name": self.name, "seed": self.seed, **{d: dataclasses.asdict(self.direction(d)) for d in DIRECTIONS}}


def no_impairment(name: str = "none") -> ImpairmentProfile:
    return ImpairmentProfile(name=name, to_remote=LinkImpairment(), to_local=LinkImpairment())


def parse_profile(text: str, profiles_file: Path | str = DEFAULT_PROFILES_FILE) -> ImpairmentProfile:
    """A named profile from ``profiles_file`` or an inline spec (module docstring); ValueError says why not."""
    if not isinstance(text, str) or not text.strip():
        raise ValueError("empty impairment profile: give a name (e.g. 'lte') or e.g. 'latency=50ms,loss=1%'")
    sections = [s.strip() for s in text.strip().split(";")]
    if any(not s for s in sections):
        raise ValueError(f"impairment profile {text!r}: empty section between ';'")
    base: dict[str, dict[str, Any]] = {d: {} for d in DIRECTIONS}
    seed = 0
    first = sections[0]
    if _NAME.match(first.lower()) and "=" not in first:
        named = load_profiles(profiles_file).get(first.lower())
        if named is None:
            known = ", ".join(sorted(load_profiles(profiles_file)))
            raise ValueError(f"unknown impairment profile {first!r}; known: {known} (or inline, e.g. 'latency=50ms')")
        base = {d: dataclasses.asdict(named.direction(d)) for d in DIRECTIONS}
        seed = named.seed
        sections = sections[1:]
    seen: set[str] = set()
    for index, section in enumerate(sections):
        direction, _, body = section.rpartition(":")
        direction = direction.strip().lower()
        where = f"impairment profile {text!r}, section {section!r}"
        if direction and direction not in DIRECTIONS:
            raise ValueError(f"{where}: direction must be one of {DIRECTIONS}, not {direction!r}")
        if not direction and index > 0:
            raise ValueError(
                f"{where}: only the first section may apply to both directions; prefix it with to_remote: or to_local:"
            )
        if direction in seen:
            raise ValueError(f"{where}: direction {direction!r} given twice")
        seen.add(direction)
        fields, section_seed = _parse_params(body, where=where, allow_seed=not direction and index == 0)
        if section_seed is not None:
            seed = section_seed
        for d in DIRECTIONS if not direction else (direction,):
            base[d] = {**base[d], **fields}
    try:
        links = {d: LinkImpairment(**base[d]) for d in DIRECTIONS}
    except ValueError as exc:
        raise ValueError(f"impairment profile {text!r}: {exc}") from None
    name = first.lower() if len(sections) == 0 else text.strip()  # a bare name stays canonical
    return ImpairmentProfile(name=name, seed=seed, **links)


def load_profiles(profiles_file: Path | str = DEFAULT_PROFILES_FILE) -> dict[str, ImpairmentProfile]:
    """Every named profile in a TOML file: ``[NAME]`` with link keys, optional ``[NAME.to_remote]`` / ``[NAME.to_local]``."""
    path = Path(profiles_file)
    try:
        data = tomllib.loads(path.read_text())
    except FileNotFoundError:
        raise ValueError(f"impairment profiles file {path} does not exist") from None
    except tomllib.TOMLDecodeError as exc:
        raise ValueError(f"impairment profiles file {path}: {exc}") from None
    profiles = {}
    for name, table in data.items():
        where = f"{path}: profile [{name}]"
        if not _NAME.match(name):
            raise ValueError(f"{where}: names are lower case letters, digits, '-' and '_'")
        if not isinstance(table, dict):
            raise ValueError(f"{where}: expected a table, got {table!r}")
        extra = set(table) - _FILE_KEYS - set(DIRECTIONS) - {"description", "seed"}
        if extra:
            raise ValueError(
                f"{where}: unknown keys {sorted(extra)}; known: {sorted(_FILE_KEYS | {'description', 'seed', *DIRECTIONS})}"
            )
        both = {k: v for k, v in table.items() if k in _FILE_KEYS}
        links = {}
        for direction in DIRECTIONS:
            override = table.get(direction, {})
            if not isinstance(override, dict) or set(override) - _FILE_KEYS:
                raise ValueError(
                    f"{where}.{direction}: expected a table with keys from {sorted(_FILE_KEYS)}, got {override!r}"
                )
            fields = {**both, **override}
            if isinstance(fields.get("rate_mbit"), str) and fields["rate_mbit"] == "unlimited":
                fields["rate_mbit"] = None
            try:
                links[direction] = LinkImpairment(**fields)
            except ValueError as exc:
                raise ValueError(f"{where}.{direction}: {exc}") from None
        try:
            profiles[name] = ImpairmentProfile(name=name, seed=table.get("seed", 0), **links)
        except ValueError as exc:
            raise ValueError(f"{where}: {exc}") from None
    return profiles


def _parse_params(body: str, *, where: str, allow_seed: bool) -> tuple[dict[str, Any], int | None]:
    fields: dict[str, Any] = {}
    seed = None
    for item in (p.strip() for p in body.split(",")):
        key, eq, value = (s.strip().lower() for s in item.partition("="))
        if not eq or not key or not value:
            raise ValueError(f"{where}: expected KEY=VALUE, got {item!r}")
        target = {
            "latency": "latency_ms",
            "jitter": "jitter_ms",
            "loss": "loss_pct",
            "rate": "rate_mbit",
            "jitter_dist": "jitter_dist",
            "seed": "seed",
        }.get(key)
        if target is None:
            raise ValueError(f"{where}: unknown key {key!r}; known: latency, jitter, jitter_dist, loss, rate, seed")
        if target in fields or (target == "seed" and seed is not None):
            raise ValueError(f"{where}: {key!r} given twice")
        if target == "seed":
            if not allow_seed:
                raise ValueError(
                    f"{where}: seed applies to the whole profile; give it in the first, undirected section"
                )
            if not re.fullmatch(r"-?[0-9]+", value):
                raise ValueError(f"{where}: seed must be an integer, not {value!r}")
            seed = int(value)
        elif target == "jitter_dist":
            fields[target] = value
        elif target == "rate_mbit" and value in ("unlimited", "none"):
            fields[target] = None
        elif target == "rate_mbit":
            fields[target] = _with_unit(key, value, _RATE_TO_MBIT, where=where, example="20mbit")
        elif target == "loss_pct":
            fields[target] = _with_unit(key, value, {"%": 1.0}, where=where, example="5%")
        else:
            fields[target] = _with_unit(key, value, _DURATION_TO_MS, where=where, example="120ms")
    return fields, seed


def _with_unit(key: str, value: str, units: dict[str, float], *, where: str, example: str) -> float:
    match = _NUMBER_UNIT.match(value)
    if not match:
        raise ValueError(f"{where}: {key}={value!r} is not a non-negative number with a unit (e.g. {key}={example})")
    number, unit = match.groups()
    if not unit:
        raise ValueError(f"{where}: {key}={value!r} needs a unit, one of {sorted(units)} (e.g. {key}={example})")
    if unit not in units:
        raise ValueError(f"{where}: {key}={value!r}: unit {unit!r} is not one of {sorted(units)}")
    return float(number) * units[unit]


def _check_number(name: str, value: Any, *, low: float, high: float, high_inclusive: bool = True) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)):
        raise ValueError(f"{name} must be a number, not {value!r}")
    if not math.isfinite(value):
        raise ValueError(f"{name} must be finite, not {value!r}")
    above = value > high if high_inclusive else value >= high
    if value < low or above:
        bracket = "]" if high_inclusive else ")"
        raise ValueError(f"{name} must be in [{low:g}, {high:g}{bracket}, not {value!r}")
