"""The camera's frame rate follows the link: down on congestion, back up while it keeps up."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import pytest

from common.messages import StreamFeedback
from remote_site.stream_rate import BitrateConfig, ColorDepthRates, DepthScaleConfig, StreamRate, StreamRateConfig


def feedback(*, frames: int, lost: int = 0, queue_ms: float = 0.0, window_s: float = 1.0) -> StreamFeedback:
    return StreamFeedback(
        camera="main",
        window_s=window_s,
        frames=frames,
        frames_lost=lost,
        bytes_received=frames * 200_000,
        latency_p50_ms=30.0 + queue_ms,
        queue_delay_ms=queue_ms,
    )


def test_starts_at_the_configured_rate_and_stays_there_while_the_link_keeps_up():
    rate = StreamRate(StreamRateConfig(max_fps=30))
    for k in range(20):
        rate.on_feedback(feedback(frames=30, queue_ms=5), now_s=0.2 * k)
    assert rate.fps == 30 and rate.decreases == 0 and not rate.congested


def test_queueing_cuts_the_rate_below_what_arrived():
    rate = StreamRate(StreamRateConfig(max_fps=30, decrease=0.8))
    rate.on_feedback(feedback(frames=5, queue_ms=400), now_s=0.0)
    assert rate.congested and rate.fps == pytest.approx(0.8 * 5)


def test_one_decrease_per_hold_time_so_the_feedback_can_catch_up():
    rate = StreamRate(StreamRateConfig(max_fps=30, hold_s=1.0))
    rate.on_feedback(feedback(frames=10, queue_ms=400), now_s=0.0)
    after_first = rate.fps
    rate.on_feedback(feedback(frames=10, queue_ms=400), now_s=0.5)
    assert rate.fps == after_first and rate.decreases == 1
    rate.on_feedback(feedback(frames=10, queue_ms=400), now_s=1.0)
    assert rate.fps < after_first and rate.decreases == 2


def test_lost_frames_are_congestion_too():
    rate = StreamRate(StreamRateConfig(max_fps=30, max_loss=0.2))
    rate.on_feedback(feedback(frames=20, lost=2), now_s=0.0)
    assert rate.fps == 30  # 9 % lost: within what the link may lose without being full
    rate.on_feedback(feedback(frames=20, lost=10), now_s=0.2)
    assert rate.congested and rate.fps < 30


def test_nothing_arriving_while_sending_drops_to_the_floor_but_not_while_idle():
    idle = StreamRate(StreamRateConfig(max_fps=30, min_fps=2))
    idle.on_feedback(feedback(frames=0), now_s=0.0, sending=False)
    assert idle.fps == 30  # the camera has nothing to show yet: no verdict on the link
    starved = StreamRate(StreamRateConfig(max_fps=30, min_fps=2))
    starved.on_feedback(feedback(frames=0), now_s=0.0, sending=True)
    assert starved.fps == 2


def test_the_rate_creeps_back_up_after_the_hold_and_never_above_the_configured_one():
    rate = StreamRate(StreamRateConfig(max_fps=30, increase_fps_per_s=2.0, hold_s=1.0))
    rate.on_feedback(feedback(frames=10, queue_ms=400), now_s=0.0)
    low = rate.fps
    rate.on_feedback(feedback(frames=7, queue_ms=0), now_s=0.5)
    assert rate.fps == low  # still within the hold: the queue may not have drained yet
    t = 0.5
    while t < 30:
        t += 0.2
        rate.on_feedback(feedback(frames=30, queue_ms=0), now_s=t)
    assert rate.fps == 30
    assert not rate.congested


def test_the_probe_stays_near_what_arrives():
    rate = StreamRate(StreamRateConfig(max_fps=30, probe_above_arrived=1.25, hold_s=0.0))
    rate.on_feedback(feedback(frames=4, queue_ms=400), now_s=0.0)
    for k in range(1, 100):  # feedback that lags: the queue does not show yet, few frames arrive
        rate.on_feedback(feedback(frames=4, queue_ms=0), now_s=0.2 * k)
    assert rate.fps <= 1.25 * 4 + 1.0


@pytest.mark.parametrize(
    "kwargs",
    [
        dict(min_fps=0),
        dict(min_fps=40, max_fps=30),
        dict(decrease=1.0),
        dict(max_loss=1.0),
        dict(target_queue_ms=float("nan")),
    ],
)
def test_bad_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        StreamRateConfig(**kwargs)


def stream_feedback(stream: str, *, frames: int, queue_ms: float = 0.0) -> StreamFeedback:
    return StreamFeedback(
        camera="main",
        stream=stream,
        window_s=1.0,
        frames=frames,
        frames_lost=0,
        bytes_received=frames * 20_000,
        latency_p50_ms=30.0 + queue_ms,
        queue_delay_ms=queue_ms,
    )


def test_on_a_thin_link_the_depth_slows_first_and_the_colour_keeps_its_rate():
    rates = ColorDepthRates(StreamRateConfig(max_fps=30), StreamRateConfig(max_fps=30, min_fps=0.5))
    t = 0.0
    for _ in range(40):  # the link carries the colour and ~3 depth frames a second: depth queues
        t += 0.1
        rates.on_feedback(stream_feedback("color", frames=30, queue_ms=200), now_s=t)
        rates.on_feedback(stream_feedback("depth", frames=3, queue_ms=200), now_s=t)
    assert rates.color.fps == 30 and rates.color.decreases == 0
    assert rates.depth.fps < 3 and rates.depth.decreases >= 2


def test_the_colour_gives_way_only_once_the_depth_is_at_its_floor_and_recovers_first():
    rates = ColorDepthRates(
        StreamRateConfig(max_fps=30, hold_s=1.0), StreamRateConfig(max_fps=30, min_fps=0.5, hold_s=1.0)
    )
    t = 0.0
    while rates.depth.fps > 0.5:  # still congested with the depth at its floor
        t += 1.0
        rates.on_feedback(stream_feedback("depth", frames=1, queue_ms=300), now_s=t)
    assert rates.color.fps == 30
    t += 1.0
    rates.on_feedback(stream_feedback("color", frames=20, queue_ms=300), now_s=t)
    assert rates.color.fps == pytest.approx(0.8 * 20) and rates.depth.fps == 0.5
    for _ in range(200):  # the link keeps up again: the colour climbs back first, then the depth
        t += 0.2
        rates.on_feedback(stream_feedback("color", frames=int(rates.color.fps), queue_ms=0), now_s=t)
        rates.on_feedback(stream_feedback("depth", frames=int(rates.depth.fps) + 1, queue_ms=0), now_s=t)
        if rates.color.fps < 30:
            assert rates.depth.fps == 0.5
    assert rates.color.fps == 30 and rates.depth.fps > 0.5


def test_on_a_thin_link_the_h264_bitrate_gives_way_after_the_depth_and_before_the_colour_rate():
    rates = ColorDepthRates(
        StreamRateConfig(max_fps=30, hold_s=1.0),
        StreamRateConfig(max_fps=30, min_fps=0.5, hold_s=1.0),
        BitrateConfig(max_kbps=2000, min_kbps=300),
    )
    t, order = 0.0, []
    while rates.color.fps == 30:  # congested whatever is cut (the worst case): who gives way, in order
        t += 1.0
        before = (rates.depth.fps, rates.bitrate.kbps)
        rates.on_feedback(stream_feedback("color", frames=30, queue_ms=300), now_s=t)
        order.append(
            "depth" if rates.depth.fps < before[0] else "bitrate" if rates.bitrate.kbps < before[1] else "colour"
        )
    assert order == sorted(order, key=["depth", "bitrate", "colour"].index), (
        order
    )  # each only once the one before is at its floor
    assert rates.depth.fps == 0.5 and rates.bitrate.kbps == 300 and rates.bitrate.decreases >= 5
    for _ in range(400):  # the link keeps up: the colour's rate, then its bitrate, then the depth
        t += 0.2
        rates.on_feedback(stream_feedback("color", frames=int(rates.color.fps), queue_ms=0), now_s=t)
        rates.on_feedback(stream_feedback("depth", frames=int(rates.depth.fps) + 1, queue_ms=0), now_s=t)
        if rates.color.fps < 30:
            assert rates.bitrate.kbps == 300 and rates.depth.fps == 0.5
        elif rates.bitrate.kbps < 2000:
            assert rates.depth.fps == 0.5
    assert rates.color.fps == 30 and rates.bitrate.kbps == 2000 and rates.depth.fps > 0.5


def test_a_still_scene_does_not_hold_the_bitrate_down():
    """x264 spends what the scene needs: few bytes arriving is no ceiling for the bitrate."""
    rates = ColorDepthRates(
        StreamRateConfig(max_fps=30),
        StreamRateConfig(max_fps=30, min_fps=30),
        BitrateConfig(max_kbps=2000, min_kbps=300),
    )
    rates.on_feedback(stream_feedback("color", frames=30, queue_ms=300), now_s=0.0)
    assert rates.bitrate.kbps == pytest.approx(1600) and rates.color.fps == 30
    t = 0.0
    while t < 60:
        t += 0.2
        rates.on_feedback(
            stream_feedback("color", frames=30, queue_ms=0), now_s=t
        )  # 20 KB pictures, ~5 Mbit/s... or less
    assert rates.bitrate.kbps == 2000


@pytest.mark.parametrize(
    "kwargs", [dict(min_kbps=0), dict(min_kbps=3000), dict(decrease=1.0), dict(max_kbps=float("inf"))]
)
def test_bad_bitrate_settings_are_refused(kwargs):
    with pytest.raises(ValueError):
        BitrateConfig(**{"max_kbps": 2000, "min_kbps": 300, **kwargs})


def depth_at_its_floor() -> tuple[ColorDepthRates, float]:
    """A controller whose depth a queueing link has cut to its 0.5 fps floor; and the time then."""
    rates = ColorDepthRates(
        StreamRateConfig(max_fps=30),
        StreamRateConfig(max_fps=30, min_fps=0.5),
        BitrateConfig(max_kbps=2000, min_kbps=300),
    )
    t = 0.0
    while rates.depth.fps > 0.5:
        t += 1.0
        rates.on_feedback(stream_feedback("depth", frames=1, queue_ms=300), now_s=t)
    return rates, t


def test_a_depth_at_its_floor_that_still_queues_does_not_cut_the_colour_which_recovers_beside_it():
    """On LTE the 0.5 fps depth (1 Mbit a frame, behind the colour at a lower priority, TCP
    retransmits on 0.5 % loss) read as congested at every window: cutting the colour for it
    ratcheted the colour down to ~1 fps, and nothing came back while the depth stayed congested."""
    rates, t = depth_at_its_floor()
    rates.on_feedback(stream_feedback("color", frames=20, queue_ms=300), now_s=t + 1.0)  # the colour queued once too
    assert rates.bitrate.kbps == pytest.approx(1600) and rates.color.fps == 30
    t += 1.0
    for _ in range(300):  # the depth queues on, the colour keeps up
        t += 0.2
        rates.on_feedback(stream_feedback("depth", frames=1, queue_ms=300), now_s=t)
        rates.on_feedback(stream_feedback("color", frames=30, queue_ms=5), now_s=t)
    assert rates.color.fps == 30 and rates.color.decreases == 0
    assert rates.bitrate.kbps == 2000  # back whole beside the congested depth
    assert rates.depth.fps == 0.5  # which grows only once nothing is congested


def test_a_depth_at_its_floor_that_is_lost_still_makes_the_colour_give_way():
    """The colour must not starve the depth: lost or missing depth frames are not a queue."""
    rates, t = depth_at_its_floor()
    t += 1.0
    lost = StreamFeedback(
        camera="main",
        stream="depth",
        window_s=2.0,
        frames=1,
        frames_lost=3,
        bytes_received=1_000_000,
        latency_p50_ms=500.0,
        queue_delay_ms=0.0,
    )
    rates.on_feedback(lost, now_s=t)
    assert rates.bitrate.kbps == pytest.approx(1600)
    t += 1.0
    rates.on_feedback(stream_feedback("depth", frames=0), now_s=t)  # sent, none arrived
    assert rates.bitrate.kbps == pytest.approx(1280) and rates.color.fps == 30
    for _ in range(30):  # a link that never carries the depth (satellite over udp): the bitrate
        t += 1.0  # gives way to its floor, the colour's rate never does
        rates.on_feedback(stream_feedback("depth", frames=0), now_s=t)
    assert rates.bitrate.at_floor and rates.color.fps == 30 and rates.color.decreases == 0
    jpeg = ColorDepthRates(StreamRateConfig(max_fps=2, min_fps=0.5), StreamRateConfig(max_fps=2, min_fps=0.5))
    for k in range(10):  # the overhead's JPEG stills (no bitrate) give their rate for a starved depth
        jpeg.on_feedback(stream_feedback("depth", frames=0), now_s=float(k))
    assert jpeg.color.fps < 2


# --- the depth's resolution (DepthScale) --------------------------------------------------

FULL_FRAME_MBIT = 1.9  # a noisy 640x480 depth frame (~240 KB); a 2x2-block one is a quarter of it


def depth_on_a_link(
    rates: ColorDepthRates, link_mbit: float | Callable[[int], float], t: float, seconds: float
) -> tuple[float, list[float]]:
    """Feed the controller what a link of ``link_mbit`` (beside a ~1 Mbit/s colour; or a function
    of the depth's scale) would report: the depth queues whenever its bytes exceed what is
    left, else both keep up. Returns the time and the depth fps sent, per step."""
    sent = []
    while seconds > 0:
        t += 0.2
        seconds -= 0.2
        link_mbit_now = link_mbit(rates.depth_scale.scale) if callable(link_mbit) else link_mbit
        depth_mbit = rates.depth.fps * FULL_FRAME_MBIT / rates.depth_scale.scale**2
        fits = depth_mbit <= link_mbit_now - 1.0
        arrived = rates.depth.fps if fits else (link_mbit_now - 1.0) / (FULL_FRAME_MBIT / rates.depth_scale.scale**2)
        rates.on_feedback(stream_feedback("color", frames=30, queue_ms=5), now_s=t)
        rates.on_feedback(stream_feedback("depth", frames=max(1, round(arrived)), queue_ms=0 if fits else 300), now_s=t)
        sent.append(rates.depth.fps)
    return t, sent


def scaled_rates(max_scale: int = 4) -> ColorDepthRates:
    return ColorDepthRates(
        StreamRateConfig(max_fps=30),
        StreamRateConfig(max_fps=30, min_fps=0.5),
        BitrateConfig(max_kbps=2000, min_kbps=300),
        DepthScaleConfig(max_scale=max_scale, downscale_below_fps=5.0, probe_after_s=10.0),
    )


def test_on_a_thin_link_the_depth_halves_its_resolution_rather_than_fall_below_its_floor_rate():
    """LTE over UDP carries ~3-4 Mbit/s: a full-resolution depth gets ~1 fps there (it got 0-0.6,
    issue 11 wants >= 5); in 2x2 or 4x4 blocks it fits several times that, the colour untouched."""
    rates = scaled_rates()
    t, sent = depth_on_a_link(rates, link_mbit=4.0, t=0.0, seconds=60.0)
    assert rates.depth_scale.scale >= 2 and rates.depth_scale.changes >= 1
    assert min(sent[-50:]) >= 5.0, sent[-50:]  # from then on at its floor rate or above
    assert rates.color.fps == 30 and rates.color.decreases == 0 and rates.bitrate.kbps == 2000


def test_a_depth_that_may_not_downscale_keeps_the_old_ladder():
    rates = scaled_rates(max_scale=1)
    t, sent = depth_on_a_link(rates, link_mbit=4.0, t=0.0, seconds=30.0)
    assert rates.depth_scale.scale == 1 and sent[-1] < 5.0


def test_when_the_link_frees_the_depth_probes_back_to_full_resolution_and_a_failed_probe_waits_longer():
    rates = scaled_rates()
    t, _ = depth_on_a_link(rates, link_mbit=4.0, t=0.0, seconds=40.0)
    coarse = rates.depth_scale.scale
    assert coarse >= 2
    t, _ = depth_on_a_link(rates, link_mbit=100.0, t=t, seconds=120.0)  # now wifi-like: room for full depth
    assert rates.depth_scale.scale == 1 and rates.depth.fps == 30
    # A link that carries the coarse depth at its top rate but never the finer one (a full
    # frame queues whatever its rate): each probe fails and waits twice as long as the one
    # before, so the finer depth is tried ever more rarely, and the depth keeps its rate.
    rates = scaled_rates(max_scale=2)
    coarse_only = lambda scale: 20.0 if scale == 2 else 1.0  # noqa: E731
    t, _ = depth_on_a_link(rates, coarse_only, t=0.0, seconds=30.0)
    assert rates.depth_scale.scale == 2
    probes_at = []
    for _ in range(1000):
        before = rates.depth_scale.scale
        t, sent = depth_on_a_link(rates, coarse_only, t=t, seconds=0.2)
        if before == 2 and rates.depth_scale.scale == 1:
            probes_at.append(t)
    gaps = np.diff(probes_at)
    assert len(gaps) >= 2 and all(b > a for a, b in zip(gaps, gaps[1:])), probes_at
    assert rates.depth.fps >= 5.0


def test_bad_depth_scale_settings_are_refused():
    for kwargs in (dict(max_scale=3), dict(downscale_below_fps=0.0), dict(probe_after_s=20, max_probe_after_s=10)):
        with pytest.raises(ValueError):
            DepthScaleConfig(**kwargs)


def test_whole_frames_asked_for_are_paced_to_a_link_that_starves_them():
    """A whole frame is 16 of 4x4 blocks: on a satellite link teaching's constant asking
    (twice a second) flooded the 3 Mbit/s and the colour was cut for it."""
    rates = scaled_rates()
    gap = rates.depth_scale.whole_gap_s
    assert gap == 0.5
    t = 0.0
    for _ in range(20):  # the depth queues (a whole frame's own serialisation on LTE): no pacing
        t += 0.2
        rates.on_feedback(stream_feedback("depth", frames=2, queue_ms=400), now_s=t)
    assert rates.depth_scale.whole_gap_s == 0.5
    for _ in range(30):  # none arrives
        t += 0.2
        rates.on_feedback(stream_feedback("depth", frames=0), now_s=t)
    assert rates.depth_scale.whole_gap_s == 8.0
    for _ in range(50):  # it no longer does: back to twice a second
        t += 0.2
        rates.on_feedback(stream_feedback("depth", frames=2, queue_ms=0), now_s=t)
    assert rates.depth_scale.whole_gap_s == 0.5
