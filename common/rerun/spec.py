"""Where a process's Rerun data goes (``--rerun MODE [ARG]``), and merging saved parts.

Modes: ``off``; ``save PATH.rrd``; ``connect URL`` (a viewer or server elsewhere);
``spawn`` (a viewer on this desktop); ``serve`` (a gRPC server plus a web viewer, for
headless hosts). Only launchers (``farside demo/remote/local/bench``) act on spawn and
serve: they start the viewer or server once and hand every service ``connect URL``.

Several processes cannot write one .rrd, so with ``save`` each service process writes its
own part (same application and recording id) into a parts directory, and the launcher
merges the parts with ``rerun rrd merge`` into one recording when it stops.
"""

from __future__ import annotations

import argparse
import logging
import os
import shutil
import sys
import uuid
from dataclasses import dataclass
from pathlib import Path

from common.processes import run_child

log = logging.getLogger("farside.rerun")

APPLICATION_ID = "farside"
MODES = ("off", "save", "connect", "spawn", "serve")
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"  # what `rerun` listens on by default


@dataclass(frozen=True)
class RerunSpec:
    mode: str = "off"
    target: str = ""  # the .rrd path (save) or the gRPC URL (connect)
    recording_id: str = ""  # shared by every process of one run: they land in one recording

    def __post_init__(self) -> None:
        if self.mode not in MODES:
            raise ValueError(f"--rerun: mode must be one of {', '.join(MODES)}, got {self.mode!r}")
        if self.mode == "save" and not self.target:
            raise ValueError("--rerun save needs a PATH (e.g. --rerun save run.rrd)")
        if self.mode == "connect" and not self.target.startswith(("rerun://", "rerun+http://", "rerun+https://")):
            raise ValueError(f"--rerun connect needs a URL like {DEFAULT_VIEWER_URL}, got {self.target!r}")

    @property
    def enabled(self) -> bool:
        return self.mode != "off"

    def with_id(self) -> RerunSpec:
        """This spec with a recording id: the given one, else a fresh one (the launcher hands it out)."""
        return self if self.recording_id or not self.enabled else RerunSpec(self.mode, self.target, uuid.uuid4().hex)

    def args(self) -> list[str]:
        """The command-line flags that give a child process this spec."""
        mode = [self.mode] + ([self.target] if self.target else [])
        return ["--rerun", *mode] + (["--rerun-id", self.recording_id] if self.recording_id else [])


def parse_rerun(values: list[str] | None, recording_id: str | None = None, *, default: str = "off") -> RerunSpec:
    """``--rerun MODE [ARG]`` as parsed by argparse (``nargs="+"``) into a spec."""
    values = values or [default]
    mode, rest = values[0], values[1:]
    if len(rest) > 1 or (rest and mode not in ("save", "connect")):
        raise ValueError(f"--rerun {' '.join(values)}: only save PATH and connect [URL] take an argument")
    target = rest[0] if rest else (DEFAULT_VIEWER_URL if mode == "connect" else "")
    return RerunSpec(mode=mode, target=target, recording_id=recording_id or "")


def add_rerun_flags(parser: argparse.ArgumentParser, *, default_help: str = "off") -> None:
    parser.add_argument(
        "--rerun",
        nargs="+",
        metavar="MODE",
        help=f"log to Rerun: spawn | save PATH.rrd | connect URL | serve | off (default {default_help})",
    )
    parser.add_argument(
        "--rerun-id", help="the shared recording id (a launcher hands it out; give both sites the same)"
    )


def display_available() -> bool:
    """A desktop to spawn a viewer on: a display and the viewer binary."""
    return bool(os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")) and shutil.which("rerun") is not None


def parts_dir(path: str | Path) -> Path:
    """Where the processes of one launcher write their parts of ``path``."""
    return Path(f"{path}.parts")


def merge_parts(out: str | Path, parts: list[Path]) -> Path:
    """Merge .rrd parts (same recording id) into ``out`` with ``rerun rrd merge``."""
    parts = [p for p in parts if p.exists() and p.stat().st_size > 0]
    if not parts:
        raise FileNotFoundError(f"no Rerun parts to merge into {out}")
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    done = run_child(
        [sys.executable, "-m", "rerun", "rrd", "merge", "--continue-on-error", *map(str, parts), "-o", str(out)],
        capture_output=True,
        text=True,
        timeout_s=300,
    )
    if done.returncode != 0:
        raise RuntimeError(f"rerun rrd merge failed: {done.stderr.strip()[-500:]}")
    return Path(out)


def merge_parts_dir(out: str | Path) -> Path | None:
    """Merge every part in ``parts_dir(out)`` into ``out`` and remove the parts; None if there were none."""
    directory = parts_dir(out)
    parts = sorted(directory.glob("*.rrd")) if directory.is_dir() else []
    if not parts:
        log.warning("rerun: no parts in %s; nothing saved to %s", directory, out)
        return None
    merged = merge_parts(out, parts)
    shutil.rmtree(directory, ignore_errors=True)
    log.info("rerun: %d parts merged into %s (open it with: rerun %s)", len(parts), merged, merged)
    return merged
