"""The camera's frame rates, fitted to the link from the local site's feedback (AIMD).

A link that cannot carry the stream shows it as queueing delay, lost frames or, at worst,
no frames at all. Then the rate drops to a fraction of what actually arrived, so the queue
drains instead of growing (video lag that builds up is the failure this exists to stop).
While the link keeps up, the rate creeps back up towards the configured one, never far
above what actually arrives. Without any feedback (no local site measuring) the camera
keeps its configured rate. Colour and depth each have a rate (``ColorDepthRates``); on a
thin link the depth slows first, and below ``DepthScaleConfig.downscale_below_fps`` it
halves its resolution instead (``DepthScale``: a quarter of the bytes, so four times the
rate for the same bandwidth), then the H.264 colour's bitrate (``Bitrate``: the same
pictures in fewer bits), and only then the colour's rate, so the colour the operator
watches keeps its rate as long as its bitrate can give way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.messages import StreamFeedback


@dataclass(frozen=True)
class StreamRateConfig:
    max_fps: float = 30.0
    min_fps: float = 1.0
    target_queue_ms: float = (
        60.0  # queueing above this is congestion (a busy CPU can reach it too: the rate then eases off)
    )
    max_loss: float = 0.2  # so is losing more than this share of the frames
    decrease: float = 0.8  # on congestion: this times the lesser of the sent and arrived rates
    increase_fps_per_s: float = 1.0  # while the link keeps up (plus ``increase_share_per_s`` of the rate)
    increase_share_per_s: float = 0.1
    probe_above_arrived: float = 1.25  # never send more than this times what arrives (plus 1 fps)
    hold_s: float = 1.0  # after a decrease, wait this long for its effect to show in the feedback

    def __post_init__(self) -> None:
        values = (
            self.max_fps,
            self.min_fps,
            self.target_queue_ms,
            self.max_loss,
            self.decrease,
            self.increase_fps_per_s,
            self.increase_share_per_s,
            self.probe_above_arrived,
            self.hold_s,
        )
        if not all(math.isfinite(v) for v in values):
            raise ValueError("stream rate settings must be finite")
        if not 0 < self.min_fps <= self.max_fps:
            raise ValueError(f"need 0 < min_fps <= max_fps, got {self.min_fps}, {self.max_fps}")
        if not 0 < self.decrease < 1 or not 0 <= self.max_loss < 1:
            raise ValueError("decrease must be in (0, 1) and max_loss in [0, 1)")


class StreamRate:
    """The frame rate to render at now; fed with every StreamFeedback for this camera."""

    def __init__(self, config: StreamRateConfig) -> None:
        self.config = config
        self.fps = config.max_fps
        self.decreases = 0
        self.congested = False
        self._last_feedback_s: float | None = None
        self._last_decrease_s = -math.inf

    def judge(self, fb: StreamFeedback, *, sending: bool) -> bool:
        """Whether this feedback shows congestion: queueing, losses, or nothing arriving while sent."""
        return fb.queue_delay_ms > self.config.target_queue_ms or self.starved(fb, sending=sending)

    def starved(self, fb: StreamFeedback, *, sending: bool) -> bool:
        """Frames lost (beyond ``max_loss``) or none arriving while sent: worse than a queue."""
        total = fb.frames + fb.frames_lost
        return (total > 0 and fb.frames_lost / total > self.config.max_loss) or (fb.frames == 0 and sending)

    def decrease(self, arrived_fps: float, now_s: float) -> None:
        self.fps = max(self.config.min_fps, self.config.decrease * min(self.fps, arrived_fps))
        self._last_decrease_s = now_s
        self.decreases += 1

    def increase(self, arrived_fps: float, dt_s: float) -> None:
        # Probe gently, and only a little beyond what arrives: the feedback lags by a window
        # plus the link's delay, and an eager probe overshoots into a queue before it shows.
        cfg = self.config
        step = (cfg.increase_fps_per_s + cfg.increase_share_per_s * self.fps) * dt_s
        ceiling = cfg.probe_above_arrived * arrived_fps + 1.0
        self.fps = max(self.fps, min(cfg.max_fps, self.fps + step, ceiling))

    def holding(self, now_s: float) -> bool:
        """Within ``hold_s`` of the last decrease: its effect may not show in the feedback yet."""
        return now_s - self._last_decrease_s < self.config.hold_s

    def on_feedback(self, fb: StreamFeedback, now_s: float, *, sending: bool = True) -> None:
        """``sending``: the camera published frames over the feedback's window (not idle)."""
        dt = 0.0 if self._last_feedback_s is None else min(now_s - self._last_feedback_s, 1.0)
        self._last_feedback_s = now_s
        arrived_fps = fb.frames / fb.window_s
        self.congested = self.judge(fb, sending=sending)
        if self.holding(now_s):
            return
        if self.congested:
            self.decrease(arrived_fps, now_s)
        else:
            self.increase(arrived_fps, dt)


@dataclass(frozen=True)
class BitrateConfig:
    max_kbps: float
    min_kbps: float
    decrease: float = 0.8  # on congestion: this times the bitrate set (not what arrived: see Bitrate)
    increase_kbps_per_s: float = 50.0  # while the link keeps up (plus ``increase_share_per_s`` of the bitrate)
    increase_share_per_s: float = 0.1

    def __post_init__(self) -> None:
        values = (self.max_kbps, self.min_kbps, self.decrease, self.increase_kbps_per_s, self.increase_share_per_s)
        if not all(math.isfinite(v) for v in values):
            raise ValueError("bitrate settings must be finite")
        if not 0 < self.min_kbps <= self.max_kbps:
            raise ValueError(f"need 0 < min_kbps <= max_kbps, got {self.min_kbps}, {self.max_kbps}")
        if not 0 < self.decrease < 1:
            raise ValueError("decrease must be in (0, 1)")


class Bitrate:
    """The H.264 colour's average bitrate to encode at now, within its bounds.

    Unlike a frame rate it is cut from what it is set to, and grows back without a ceiling
    from what arrives: x264 spends what the scene needs up to the bitrate, so a still
    scene arrives at a fraction of it and says nothing about what the link could carry.
    """

    def __init__(self, config: BitrateConfig) -> None:
        self.config = config
        self.kbps = config.max_kbps
        self.decreases = 0

    @property
    def at_floor(self) -> bool:
        return self.kbps <= self.config.min_kbps

    def decrease(self) -> None:
        self.kbps = max(self.config.min_kbps, self.config.decrease * self.kbps)
        self.decreases += 1

    def increase(self, dt_s: float) -> None:
        cfg = self.config
        self.kbps = min(
            cfg.max_kbps, self.kbps + (cfg.increase_kbps_per_s + cfg.increase_share_per_s * self.kbps) * dt_s
        )


@dataclass(frozen=True)
class DepthScaleConfig:
    max_scale: int = 1  # 1: the depth always at full resolution; 2, 4: blocks of 2x2, 4x4 pixels allowed
    downscale_below_fps: float = 5.0  # a cut below this halves the resolution instead (issue 11: depth >= 5 fps on lte)
    probe_after_s: float = 10.0  # at 4x that rate (or its top) this long: try twice the resolution
    max_probe_after_s: float = 80.0  # a probe cut back at once waits twice as long before the next, up to this
    # Whole frames asked for while in blocks (registration, clicks) go at most this often;
    # the gap doubles (up to max_whole_gap_s) whenever the depth starves, and shrinks back while it does not.
    min_whole_gap_s: float = 0.5
    max_whole_gap_s: float = 8.0

    def __post_init__(self) -> None:
        if self.max_scale not in (1, 2, 4):
            raise ValueError(f"max_scale must be 1, 2 or 4, got {self.max_scale}")
        values = (
            self.downscale_below_fps,
            self.probe_after_s,
            self.max_probe_after_s,
            self.min_whole_gap_s,
            self.max_whole_gap_s,
        )
        if not all(math.isfinite(v) and v > 0 for v in values) or self.max_probe_after_s < self.probe_after_s:
            raise ValueError("depth scale settings must be positive, max_probe_after_s >= probe_after_s")
        if self.max_whole_gap_s < self.min_whole_gap_s:
            raise ValueError("max_whole_gap_s must be >= min_whole_gap_s")


class DepthScale:
    """The depth's block size (1: full resolution; 2, 4: a quarter, a sixteenth of the pixels).

    Halved resolution at the same rate is a quarter of the bytes, so a step down keeps the
    bandwidth and takes four times the frames; a step up (a probe, once the depth has held
    four times its floor rate for ``probe_after_s``) takes a quarter of them. A probe that is
    cut back within its wait doubles the wait (up to ``max_probe_after_s``), so a link that
    cannot carry the finer depth is asked less and less often. The finer depth is worth more
    than the rate above its floor (clicks, registration and maps need the resolution; the
    floor is what an operator needs to see), so the step up is tried as soon as the same
    bandwidth would give the finer depth its floor rate."""

    def __init__(self, config: DepthScaleConfig) -> None:
        self.config = config
        self.scale = 1
        self.changes = 0
        self.whole_gap_s = config.min_whole_gap_s  # asked-for whole frames go no closer than this
        self._last_gap_growth_s = -math.inf
        self._wait_s = config.probe_after_s
        self._probed_s = -math.inf
        self._top_since_s: float | None = None

    @property
    def at_floor(self) -> bool:
        return self.scale >= self.config.max_scale

    def down(self, depth: StreamRate, now_s: float) -> None:
        self.scale *= 2
        self.changes += 1
        depth.fps = min(depth.config.max_fps, 4.0 * depth.fps)
        failed_probe = now_s - self._probed_s < self._wait_s
        self._wait_s = (
            min(self.config.max_probe_after_s, 2 * self._wait_s) if failed_probe else self.config.probe_after_s
        )
        self._top_since_s = None

    def pace_whole_frames(self, depth_starved: bool, now_s: float, hold_s: float) -> None:
        """Whole frames cost scale^2 blocks: a link that loses them, or carries none, gets them
        ever less often (twice the gap per ``hold_s`` while the depth starves; x0.9 per feedback
        while it does not). A queue alone does not: a whole frame on LTE queues behind its own
        ~190 ms, and pacing them for it failed the weld path's registration there."""
        cfg = self.config
        if depth_starved:
            if now_s - self._last_gap_growth_s >= hold_s:
                self.whole_gap_s = min(cfg.max_whole_gap_s, 2.0 * self.whole_gap_s)
                self._last_gap_growth_s = now_s
        else:
            self.whole_gap_s = max(cfg.min_whole_gap_s, 0.9 * self.whole_gap_s)

    def maybe_up(self, depth: StreamRate, now_s: float, *, congested: bool) -> None:
        """After each feedback: once the depth has kept a rate at which the finer depth would
        still meet its floor (4 x ``downscale_below_fps``, or its top rate) for the probe's
        wait (its cuts included, as long as they stay above that), and nothing is congested
        now, try twice the resolution."""
        if self.scale == 1 or depth.fps < min(depth.config.max_fps, 4.0 * self.config.downscale_below_fps):
            self._top_since_s = None
            return
        if self._top_since_s is None:
            self._top_since_s = now_s
        elif now_s - self._top_since_s >= self._wait_s and not congested:
            self.scale //= 2
            self.changes += 1
            depth.fps = max(depth.config.min_fps, depth.fps / 4.0)
            self._probed_s, self._top_since_s = now_s, None


class ColorDepthRates:
    """Colour and depth at their own rates on one link, colour first.

    Both streams share the link, so congestion seen on either is the link's: the depth
    (~10x the colour's bytes) gives way first, its rate and, below
    ``DepthScaleConfig.downscale_below_fps``, its resolution (``depth_scale``), down to
    its floor (its least rate at its coarsest resolution), then the colour's bitrate
    (H.264: ``bitrate``; None for JPEG), down to its floor, and only then the colour's rate.
    A depth at its floor whose frames only queue (behind the colour, at a lower priority; a
    0.5 fps stream's latency is its own serialisation) cuts nothing: cutting the colour for
    it ratcheted the colour down to ~1 fps on LTE. A depth at its floor that is lost or does
    not arrive at all still makes the colour's bitrate give way, so the colour cannot starve
    it, but never an H.264 colour's rate (a JPEG colour, which has no bitrate, gives its rate). While the colour
    keeps up it climbs back, its rate first and then its bitrate, whatever the depth says;
    the depth climbs only once nothing is congested and the colour is whole. One decrease
    per ``hold_s`` for all of them, so the feedback of one can show before the next.
    """

    def __init__(
        self,
        color: StreamRateConfig,
        depth: StreamRateConfig,
        bitrate: BitrateConfig | None = None,
        depth_scale: DepthScaleConfig = DepthScaleConfig(),
    ) -> None:
        self.color, self.depth = StreamRate(color), StreamRate(depth)
        self.bitrate = None if bitrate is None else Bitrate(bitrate)
        self.depth_scale = DepthScale(depth_scale)
        self._arrived_fps = {"color": color.max_fps, "depth": depth.max_fps}
        self._congested = {"color": False, "depth": False}
        self._last_feedback_s: dict[str, float] = {}  # per stream: each grows at its own feedback's pace
        self._last_decrease_s = -math.inf

    @property
    def congested(self) -> bool:
        return any(self._congested.values())

    @property
    def depth_at_floor(self) -> bool:
        """The depth at its least rate and its coarsest resolution: it has nothing left to give."""
        return self.depth.fps <= self.depth.config.min_fps and self.depth_scale.at_floor

    @property
    def color_whole(self) -> bool:
        """The colour at its top rate and bitrate."""
        bitrate = self.bitrate
        return self.color.fps >= self.color.config.max_fps and (
            bitrate is None or bitrate.kbps >= bitrate.config.max_kbps
        )

    def on_feedback(self, fb: StreamFeedback, now_s: float, *, sending: bool = True) -> None:
        """``fb.stream`` says which stream it measured; ``sending``: that stream was published
        over the feedback's window."""
        own = self.color if fb.stream == "color" else self.depth
        last_s = self._last_feedback_s.get(fb.stream)
        dt = 0.0 if last_s is None else min(now_s - last_s, 1.0)
        self._last_feedback_s[fb.stream] = now_s
        self._arrived_fps[fb.stream] = fb.frames / fb.window_s
        self._congested[fb.stream] = own.congested = own.judge(fb, sending=sending)
        if fb.stream == "depth":
            starved = self.depth.starved(fb, sending=sending)
            self.depth_scale.pace_whole_frames(starved, now_s, self.depth.config.hold_s)
        if now_s - self._last_decrease_s >= max(self.color.config.hold_s, self.depth.config.hold_s):
            self._adjust(fb, now_s, dt, sending=sending)
        self.depth_scale.maybe_up(self.depth, now_s, congested=self.congested)

    def _adjust(self, fb: StreamFeedback, now_s: float, dt: float, *, sending: bool) -> None:
        bitrate, scale = self.bitrate, self.depth_scale
        if self._congested[fb.stream]:
            if not self.depth_at_floor:
                self.depth.decrease(self._arrived_fps["depth"], now_s)
                if self.depth.fps < scale.config.downscale_below_fps and not scale.at_floor:
                    scale.down(self.depth, now_s)
            elif fb.stream == "depth" and not self.depth.starved(fb, sending=sending):
                return  # at its floor and only queued: that is the depth's own wait; the colour is not cut for it
            elif bitrate is not None and not bitrate.at_floor:
                bitrate.decrease()
            elif fb.stream == "depth" and bitrate is not None:
                # Starved at its floor, the H.264 colour's bitrate at its own: the colour the
                # operator steers by is cut in rate only for its own congestion (over satellite
                # udp QUIC carries ~0.3 Mbit/s, the depth never fits, and cutting the colour for
                # it took it to ~1 fps). A JPEG colour (the overhead map camera) still gives its
                # rate: over lte its 2 fps of stills kept its depth from ever arriving whole.
                return
            else:
                self.color.decrease(self._arrived_fps["color"], now_s)
            self._last_decrease_s = now_s
        elif fb.stream == "color":
            if self.color.fps < self.color.config.max_fps:
                self.color.increase(self._arrived_fps["color"], dt)
            elif bitrate is not None and bitrate.kbps < bitrate.config.max_kbps:
                bitrate.increase(dt)
        elif not self.congested and self.color_whole:
            self.depth.increase(self._arrived_fps["depth"], dt)
