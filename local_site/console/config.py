"""The console service's settings (the ``[service.settings]`` table in deploy/local_site.toml)."""

from __future__ import annotations

from dataclasses import dataclass, field

from common.limits import RateLimit

LOOPBACK_HOSTS = ("127.0.0.1", "localhost", "::1")  # served to this machine only


@dataclass(frozen=True)
class ConsoleConfig:
    host: str = "127.0.0.1"  # beyond loopback (e.g. 0.0.0.0) only with tls_dir: the page moves the robot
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
    request_workers: int = 8  # threads waiting on the services' answers, shared by the pages
    stop_workers: int = 4  # threads of STOP's own: a stop never waits behind other requests
    page_max_in_flight: int = 4  # a page's requests waiting at once; more are refused "busy"
    # Each page's own budget, below the services' per-key limits (common/limits.py), so a
    # flooding page is throttled here and the other pages keep theirs. STOP is exempt.
    page_rate_limit: RateLimit = field(default_factory=lambda: RateLimit(rate_hz=10.0, burst=30))
    # Who may use the page (access.py): its own origin and a logged-in session only, since
    # any other web site open in the operator's browser could otherwise drive the robot.
    origins: tuple[str, ...] = ()  # origins allowed besides the console's own, e.g. "https://ops.example:8080"
    token_file: str = ""  # an owner-only file holding the login token or password (else a new token per start)
    tls_dir: str = ""  # a `farside certs` directory: HTTPS with its console identity (needed beyond loopback)
    max_sessions: int = 32  # logged-in browsers kept; the oldest is forgotten beyond this
    # Direct teleoperation (teleop.py). The base is the authority on its envelope (0.8 m/s,
    # 0.5 m/s², 1 rad/s: remote_site/base_limits.py); the console refuses beyond these.
    control_timeout_s: float = 1.0  # the control lease lapses after this long without input or heartbeat
    drive_max_linear_m_s: float = 0.8
    drive_max_angular_rad_s: float = 1.0
    jog_joint_rad_s: float = 0.5  # a joint jog at full speed scale (below every joint's velocity limit)
    jog_tool_m_s: float = 0.05  # a tool jog at full speed scale
    jog_tool_rad_s: float = 0.3  # a tool tilt or roll at full speed scale
    jog_restart_s: float = 0.5  # a jog after this long idle starts again from the measured joints
    teleop_max_hz: float = 50.0  # cmd_vel and arm targets go out at most this often (newest wins)
    predict_rate_hz: float = 20.0  # the predictive display (predictive.py) pushed to each page
    # Teleop messages stream at ~20 Hz while a key is held: a budget of their own, not page_rate_limit.
    teleop_rate_limit: RateLimit = field(default_factory=lambda: RateLimit(rate_hz=200.0, burst=100))

    def __post_init__(self) -> None:
        if not 0 <= self.port <= 65535:
            raise ValueError(f"port must be in [0, 65535], got {self.port}")
        if not self.cameras:
            raise ValueError("at least one camera is required")
        for name in (
            "state_rate_hz",
            "edit_timeout_s",
            "command_timeout_s",
            "request_timeout_s",
            "stop_timeout_s",
            "bind_retry_s",
            "frame_ack_timeout_s",
            "health_stale_s",
            "control_timeout_s",
            "drive_max_linear_m_s",
            "drive_max_angular_rad_s",
            "jog_joint_rad_s",
            "jog_tool_m_s",
            "jog_tool_rad_s",
            "jog_restart_s",
            "teleop_max_hz",
            "predict_rate_hz",
        ):
            if getattr(self, name) <= 0:
                raise ValueError(f"{name} must be positive")
        if min(self.request_workers, self.stop_workers, self.page_max_in_flight) < 1:
            raise ValueError("request_workers, stop_workers and page_max_in_flight must be at least 1")
        if self.max_request_bytes < 256:
            raise ValueError("max_request_bytes must be at least 256")
        if self.max_sessions < 1:
            raise ValueError("max_sessions must be at least 1")
        if self.host not in LOOPBACK_HOSTS and not self.tls_dir:
            raise ValueError(
                f"host {self.host!r} serves other machines: the console then needs HTTPS, so the login and "
                "the robot's commands cannot be read or forged on the way; set tls_dir to a "
                '`farside certs` directory (see local_site/console/README.md), or keep host = "127.0.0.1"'
            )
        for origin in self.origins:
            scheme, sep, rest = origin.partition("://")
            if scheme not in ("http", "https") or not sep or not rest or "/" in rest:
                raise ValueError(f'origins: {origin!r} is not an origin like "https://host:port" (no path)')
