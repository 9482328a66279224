"""The console service's settings (the ``[service.settings]`` table in deploy/local_site.toml)."""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class ConsoleConfig:
    host: str = "127.0.0.1"  # 0.0.0.0 serves other hosts too: the page can move the robot, so only on a trusted network
    port: int = 8080
    cameras: tuple[str, ...] = ("main",)
    state_rate_hz: float = 5.0  # state pushed to each page
    edit_timeout_s: float = 5.0  # a click fuses several depth frames: a few seconds at most
    command_timeout_s: float = 60.0  # simulate/execute plan the whole program
    request_timeout_s: float = 10.0  # registration start
    stop_timeout_s: float = 2.0  # the driver and the base both answer a stop at once
    bind_retry_s: float = 2.0  # a busy port is retried (another console on this host), not a crash
    max_request_bytes: int = 16_384  # a browser request is small; anything bigger is refused
    frame_ack_timeout_s: float = 2.0  # a page that stops acknowledging frames gets the next one anyway
    health_stale_s: float = 3.0  # a service whose health (1 Hz) is older than this is shown stale

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if not self.cameras:
            raise ValueError("at least one camera is required")
        for name in ("state_rate_hz", "edit_timeout_s", "command_timeout_s", "request_timeout_s", "stop_timeout_s",
                     "bind_retry_s", "frame_ack_timeout_s", "health_stale_s"):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if self.max_request_bytes < 256:
            raise ValueError("max_request_bytes must be at least 256")
