"""Impairment profiles: the inline syntax, the named profiles file, and clear errors."""

from __future__ import annotations

import pytest

from common.impairment import DIRECTIONS, ImpairmentProfile, LinkImpairment, load_profiles, parse_profile

REQUIRED_NAMES = ("none", "lan", "wifi", "lte", "satellite", "lossy", "congested")


def test_every_named_profile_loads_and_parses_by_name():
    profiles = load_profiles()
    assert set(REQUIRED_NAMES) <= set(profiles)
    for name, profile in profiles.items():
        assert parse_profile(name) == profile
        assert parse_profile(name.upper()) == profile  # names are case-insensitive
    assert profiles["none"].to_remote.is_perfect and profiles["none"].to_local.is_perfect
    assert profiles["lossy"].to_remote.loss_pct == 10  # the exactly-once stress rate
    jittery = profiles["jittery"].to_local  # issue 12's 150 ms / 40 ms / 7 % case
    assert (jittery.latency_ms, jittery.jitter_ms, jittery.loss_pct) == (150, 40, 7)
    congested = profiles["congested"]
    assert congested.to_local.rate_mbit is not None and congested.to_remote.rate_mbit is not None
    assert profiles["satellite"].to_local.latency_ms >= 240  # physics of a geostationary hop


def test_inline_both_directions():
    p = parse_profile("latency=120ms,jitter=30ms,loss=5%,rate=20mbit")
    expected = LinkImpairment(latency_ms=120, jitter_ms=30, loss_pct=5, rate_mbit=20)
    assert p.to_remote == p.to_local == expected
    assert p.seed == 0 and p.name == "latency=120ms,jitter=30ms,loss=5%,rate=20mbit"
    assert p.to_remote.rate_bytes_per_s == 2.5e6


@pytest.mark.parametrize(
    ("text", "latency_ms"),
    [
        ("latency=1.5s", 1500.0),
        ("latency=250us", 0.25),
        ("latency=.5ms", 0.5),
        ("LATENCY=20MS", 20.0),
        ("latency = 7 ms", 7.0),
    ],
)
def test_duration_units(text, latency_ms):
    assert parse_profile(text).to_local.latency_ms == pytest.approx(latency_ms)


@pytest.mark.parametrize(
    ("text", "rate_mbit"),
    [
        ("rate=500kbit", 0.5),
        ("rate=20mbit", 20.0),
        ("rate=1.5gbit", 1500.0),
        ("rate=5Mbit", 5.0),
        ("rate=unlimited", None),
    ],
)
def test_rate_units(text, rate_mbit):
    assert parse_profile(text).to_remote.rate_mbit == (pytest.approx(rate_mbit) if rate_mbit else None)


def test_per_direction_sections():
    p = parse_profile("to_remote:latency=50ms;to_local:latency=80ms,rate=5mbit")
    assert p.to_remote == LinkImpairment(latency_ms=50)
    assert p.to_local == LinkImpairment(latency_ms=80, rate_mbit=5)


def test_base_section_then_direction_overrides_and_seed():
    p = parse_profile("latency=40ms,jitter=4ms,seed=7;to_local:rate=5mbit,jitter=0ms")
    assert p.seed == 7
    assert p.to_remote == LinkImpairment(latency_ms=40, jitter_ms=4)
    assert p.to_local == LinkImpairment(latency_ms=40, jitter_ms=0, rate_mbit=5)


def test_named_profile_with_overrides():
    lte = parse_profile("lte")
    p = parse_profile("lte;to_local:loss=3%,jitter_dist=uniform")
    assert p.to_remote == lte.to_remote
    assert p.to_local.loss_pct == 3 and p.to_local.jitter_dist == "uniform"
    assert p.to_local.rate_mbit == lte.to_local.rate_mbit
    both = parse_profile("lte;loss=2%,seed=3")
    assert both.to_remote.loss_pct == both.to_local.loss_pct == 2 and both.seed == 3


@pytest.mark.parametrize(
    ("text", "reason"),
    [
        ("", "empty impairment profile"),
        ("bogus", "unknown impairment profile 'bogus'; known: "),
        ("latency=120", "needs a unit"),
        ("latency=120mbit", "unit 'mbit' is not one of"),
        ("loss=5", "needs a unit, one of ['%']"),
        ("rate=20", "needs a unit, one of ['gbit', 'kbit', 'mbit']"),
        ("rate=20mbps", "unit 'mbps' is not one of"),
        ("latency=-3ms", "is not a non-negative number"),
        ("latency=abc", "is not a non-negative number"),
        ("latency=nanms", "is not a non-negative number"),
        ("loss=100%", "loss_pct must be in [0, 100)"),
        ("loss=150%", "loss_pct must be in [0, 100)"),
        ("rate=0mbit", "rate_mbit must be at least"),
        ("latency=61s", "latency_ms must be in [0, 60000]"),
        ("latency", "unknown impairment profile 'latency'"),
        ("latency,loss=1%", "expected KEY=VALUE, got 'latency'"),
        ("latency=", "expected KEY=VALUE"),
        ("delay=5ms", "unknown key 'delay'; known: latency"),
        ("latency=1ms,latency=2ms", "'latency' given twice"),
        ("to_moon:latency=1ms", "direction must be one of"),
        ("to_local:latency=1ms;to_local:loss=1%", "direction 'to_local' given twice"),
        ("to_local:latency=1ms;loss=1%", "only the first section may apply to both directions"),
        ("latency=1ms;;loss=1%", "empty section"),
        ("to_local:seed=3", "seed applies to the whole profile"),
        ("seed=x", "seed must be an integer"),
        ("jitter=1ms,jitter_dist=pareto", "jitter_dist must be one of"),
    ],
)
def test_bad_inline_profiles_say_why(text, reason):
    with pytest.raises(ValueError) as info:
        parse_profile(text)
    assert reason in str(info.value)


def test_link_impairment_validation():
    with pytest.raises(ValueError, match="latency_ms must be a number"):
        LinkImpairment(latency_ms="5")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="jitter_ms must be a number"):
        LinkImpairment(jitter_ms=True)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="latency_ms must be finite"):
        LinkImpairment(latency_ms=float("inf"))
    with pytest.raises(ValueError, match="needs a non-empty name"):
        ImpairmentProfile(name="", to_remote=LinkImpairment(), to_local=LinkImpairment())
    with pytest.raises(ValueError, match="seed must be an integer"):
        ImpairmentProfile(name="x", to_remote=LinkImpairment(), to_local=LinkImpairment(), seed=1.5)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    ("toml", "reason"),
    [
        ("[bad]\nlatency_ms = -1\n", "profile [bad].to_remote: latency_ms must be in [0, 60000], not -1"),
        ("[bad]\nlatency = 5\n", "profile [bad]: unknown keys ['latency']"),
        ("[bad]\n[bad.to_local]\nloss = 5\n", "profile [bad].to_local: expected a table with keys from"),
        ('[bad]\nrate_mbit = "fast"\n', "rate_mbit must be a number, not 'fast'"),
        ("[Bad]\n", "names are lower case"),
        ('[bad]\nseed = "x"\n', "seed must be an integer"),
        ("[bad\n", "impairment profiles file"),
    ],
)
def test_bad_profiles_file_says_where_and_why(tmp_path, toml, reason):
    path = tmp_path / "profiles.toml"
    path.write_text(toml)
    with pytest.raises(ValueError) as info:
        parse_profile("bad", path)
    assert reason in str(info.value) and str(path) in str(info.value)


def test_profiles_file_per_direction_and_missing_file(tmp_path):
    path = tmp_path / "profiles.toml"
    path.write_text('[up]\nlatency_ms = 10\nseed = 4\n[up.to_local]\nrate_mbit = 2\njitter_dist = "uniform"\n')
    p = parse_profile("up", path)
    assert p.seed == 4 and p.to_remote == LinkImpairment(latency_ms=10)
    assert p.to_local == LinkImpairment(latency_ms=10, rate_mbit=2, jitter_dist="uniform")
    with pytest.raises(ValueError, match="does not exist"):
        parse_profile("up", tmp_path / "nope.toml")


def test_profile_round_trips_through_its_description():
    for profile in load_profiles().values():
        again = parse_profile(profile.describe())
        assert all(again.direction(d) == profile.direction(d) for d in DIRECTIONS) and again.seed == profile.seed
        assert profile.to_dict()["to_local"]["latency_ms"] == profile.to_local.latency_ms
