"""The camera's frame rate, fitted to the link from the local site's feedback (AIMD).

A link that cannot carry the stream shows it as queueing delay, lost frames or, at worst,
no frames at all. Then the rate drops to a fraction of what actually arrived, so the queue
drains instead of growing (video lag that builds up is the failure this exists to stop).
While the link keeps up, the rate creeps back up towards the configured one, never far
above what actually arrives. Without any
feedback (no local site measuring) the camera keeps its configured rate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from common.messages import StreamFeedback


@dataclass(frozen=True)
class StreamRateConfig:
    max_fps: float = 30.0
    min_fps: float = 1.0
    target_queue_ms: float = 60.0  # queueing above this is congestion (a busy CPU can reach it too: the rate then eases off)
    max_loss: float = 0.2  # so is losing more than this share of the frames
    decrease: float = 0.8  # on congestion: this times the lesser of the sent and arrived rates
    increase_fps_per_s: float = 1.0  # while the link keeps up (plus ``increase_share_per_s`` of the rate)
    increase_share_per_s: float = 0.1
    probe_above_arrived: float = 1.25  # never send more than this times what arrives (plus 1 fps)
    hold_s: float = 1.0  # after a decrease, wait this long for its effect to show in the feedback

    def __post_init__(self) -> None:
        values = (self.max_fps, self.min_fps, self.target_queue_ms, self.max_loss, self.decrease,
                  self.increase_fps_per_s, self.increase_share_per_s, self.probe_above_arrived, self.hold_s)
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

    def on_feedback(self, fb: StreamFeedback, now_s: float, *, sending: bool = True) -> None:
        """``sending``: the camera published frames over the feedback's window (not idle)."""
        cfg = self.config
        dt = 0.0 if self._last_feedback_s is None else min(now_s - self._last_feedback_s, 1.0)
        self._last_feedback_s = now_s
        arrived_fps = fb.frames / fb.window_s
        total = fb.frames + fb.frames_lost
        self.congested = (fb.queue_delay_ms > cfg.target_queue_ms
                          or (total > 0 and fb.frames_lost / total > cfg.max_loss)
                          or (fb.frames == 0 and sending))
        if self.congested:
            if now_s - self._last_decrease_s >= cfg.hold_s:
                self.fps = max(cfg.min_fps, cfg.decrease * min(self.fps, arrived_fps))
                self._last_decrease_s = now_s
                self.decreases += 1
        elif now_s - self._last_decrease_s >= cfg.hold_s:
            # Probe gently, and only a little beyond what arrives: the feedback lags by a window
            # plus the link's delay, and an eager probe overshoots into a queue before it shows.
            step = (cfg.increase_fps_per_s + cfg.increase_share_per_s * self.fps) * dt
            ceiling = cfg.probe_above_arrived * arrived_fps + 1.0
            self.fps = max(self.fps, min(cfg.max_fps, self.fps + step, ceiling))
