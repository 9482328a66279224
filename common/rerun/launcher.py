"""What a launcher (``farside demo``, ``farside remote/local``, the bench) does for Rerun.

It hands out the recording id, resolves the mode into what its children do, sends the
blueprint once, and at the end merges the saved parts into one recording:

- ``spawn``: starts a viewer on this desktop; children ``connect`` to it;
- ``serve``: hosts a gRPC server in this process plus a web viewer; children ``connect``;
- ``connect URL``: children connect there too;
- ``save PATH``: children save parts into ``PATH.parts/``; merged into PATH on close.
  A launcher under another one (``farside remote`` under the demo) is handed that parts
  directory itself: its services write there too and the top launcher merges once.
"""

from __future__ import annotations

import logging
import os
import shutil
import socket
import subprocess
import tempfile
import time
from pathlib import Path
from typing import Any

from common.processes import free_port, start_child, stop_process
from common.rerun.spec import APPLICATION_ID, RerunSpec, display_available, merge_parts_dir, parse_rerun, parts_dir
from common.rerun.stream import RerunLog

log = logging.getLogger("farside.rerun")

DEFAULT_WEB_PORT = 9090
VIEWER_START_TIMEOUT_S = 10.0


class RerunLauncher:
    """Use as ``with RerunLauncher(spec, ...) as rerun:`` and give children ``rerun.child.args()``."""

    def __init__(
        self,
        spec: RerunSpec,
        *,
        cameras: tuple[str, ...],
        name: str,
        send_blueprint: bool = True,
        web_port: int = DEFAULT_WEB_PORT,
    ) -> None:
        self.spec, self.web_port = spec.with_id(), web_port
        self.cameras, self.name, self.send_blueprint = cameras, name, send_blueprint
        self.child = RerunSpec()  # what every child process gets
        self.log = RerunLog.off()  # the launcher's own logging (blueprint, link impairment)
        self._server: Any = None  # keeps the in-process gRPC server alive (serve)
        self._viewer: subprocess.Popen | None = None  # the native viewer (spawn)
        self.url = ""
        self._merge = spec.mode == "save"  # the top launcher merges the parts of every process

    def __enter__(self) -> RerunLauncher:
        spec = self.spec
        if not spec.enabled:
            return self
        rid = spec.recording_id
        if spec.mode == "save" and Path(spec.target).is_dir():  # a launcher above us merges: pass its parts on
            self.child, self._merge = spec, False
        elif spec.mode == "save":
            directory = parts_dir(spec.target)
            directory.mkdir(parents=True, exist_ok=True)
            self.child = RerunSpec("save", str(directory), rid)
        elif spec.mode == "connect":
            self.child = RerunSpec("connect", spec.target, rid)
        else:
            import rerun as rr  # only launchers that show a viewer need it here

            if spec.mode == "spawn":
                self.url = self._spawn_viewer()
            else:  # serve: a gRPC server in this process, and a web viewer reading from it
                self._server = rr.RecordingStream(APPLICATION_ID, recording_id=rid)
                self.url = self._server.serve_grpc(grpc_port=free_port())
                rr.serve_web_viewer(web_port=self.web_port, open_browser=False, connect_to=self.url)
                log.warning("rerun: web viewer on http://<this host>:%d (data at %s)", self.web_port, self.url)
            self.child = RerunSpec("connect", self.url, rid)
        if self.send_blueprint:  # the top launcher: the layout, and its own items (link impairment)
            self.log = RerunLog(self.child, process=self.name)
            self.log.blueprint(self.cameras)
        log.info("rerun: %s, recording id %s", self.describe(), rid)
        return self

    def _spawn_viewer(self) -> str:
        """The native viewer as a child that dies with this launcher (``rr.spawn`` detaches
        it, and a viewer left behind keeps its port); its gRPC URL once it listens."""
        port = free_port()
        self._viewer = start_child(
            [shutil.which("rerun") or "rerun", "--port", str(port), "--memory-limit", "75%"],
            env={**os.environ, "RERUN_APP_ONLY": "true"},
        )
        deadline = time.monotonic() + VIEWER_START_TIMEOUT_S
        while self._viewer.poll() is None and time.monotonic() < deadline:
            with socket.socket() as s:
                if s.connect_ex(("127.0.0.1", port)) == 0:
                    return f"rerun+http://127.0.0.1:{port}/proxy"
            time.sleep(0.05)
        raise RuntimeError(f"the Rerun viewer did not listen on port {port} within {VIEWER_START_TIMEOUT_S:.0f} s")

    def site_args(self) -> list[str]:
        """Flags for a site launcher under this one: the same sink (our parts directory), no second blueprint."""
        return [*self.child.args(), "--rerun-no-blueprint"] if self.child.enabled else []

    def describe(self) -> str:
        s = self.spec
        return {
            "off": "off",
            "save": f"saving to {s.target}",
            "connect": f"logging to {s.target}",
            "spawn": f"viewer spawned at {self.url}",
            "serve": f"serving at {self.url}",
        }[s.mode]

    def link_stats(self, stats: dict[str, Any], *, group: str = "link/impairment") -> None:
        """The realised impairment of a proxy (``ImpairmentProxy.stats()``) as time series."""
        for direction in ("to_remote", "to_local"):
            d = stats.get(direction)
            if d:
                self.log.scalars(
                    f"{group}/{direction}",
                    {
                        "delay_p50_ms": d["delay_ms"].get("p50", float("nan")),
                        "loss_rate": d["loss"]["rate"],
                        "throughput_mbit": d["throughput_mbit"],
                        "queue_bytes": float(d["queue_bytes"]),
                    },
                )

    def __exit__(self, *_exc: object) -> None:
        self.log.close()
        if self._viewer is not None:  # it would die with us anyway; this is the orderly way
            stop_process(self._viewer, name="rerun viewer", timeout_s=2.0)
        if self._merge:
            try:
                merged = merge_parts_dir(self.spec.target)
            except (RuntimeError, OSError, subprocess.TimeoutExpired) as exc:  # the parts stay, to merge by hand
                log.error("rerun: could not merge %s: %s", parts_dir(self.spec.target), exc)
                merged = None
            if merged is not None:
                log.warning("rerun: recording saved to %s; open it with: rerun %s", merged, merged)
        self._server = None


def cameras_of(settings: list[dict[str, Any]]) -> tuple[str, ...]:
    """The camera names in a site's service settings (``camera`` or ``cameras`` keys)."""
    names: list[str] = []
    for s in settings:
        for cam in ([s["camera"]] if "camera" in s else []) + list(s.get("cameras", ())):
            if cam not in names:
                names.append(cam)
    return tuple(names) or ("main",)


def demo_rerun_spec(values: list[str] | None, recording_id: str | None = None) -> RerunSpec:
    """The demo's ``--rerun``: as given, else a viewer where a desktop exists, else a file."""
    if values:
        return parse_rerun(values, recording_id)
    if display_available():
        return parse_rerun(["spawn"], recording_id)
    path = Path(tempfile.gettempdir()) / f"farside-demo-{time.strftime('%Y%m%d-%H%M%S')}.rrd"
    log.warning("rerun: no display here; saving the recording to %s", path)
    return parse_rerun(["save", str(path)], recording_id)
