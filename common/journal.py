"""What an operator did, kept on disk so a restarted service finds it again.

A :class:`Journal` is one service's folder in the site's state directory
(``<state-dir>/<service>/``), one file per record (``path``, ``imu_calibration``, a camera's
registration, a planning task, ...). Each write replaces the record whole: the new bytes go
to a temporary file, which is fsync'd and renamed over the old one, and the folder is
fsync'd, so after a crash (or a power cut) the record is the old one or the new one, never
half of either. A caller answers "done" only after ``write`` returned True: what was
acknowledged is on the disk.

On disk a record is a msgpack map (the project's codec: numpy arrays as raw bytes)::

    {"format": "farside.journal", "record": NAME, "version": V, "written_ns": T,
     "crc32": C, "body": <msgpack bytes of the caller's value>}

Faults never stop the service; it keeps working from memory and says why:
- a record that does not read (truncated, bit flips, not ours, a version this code does not
  know) is renamed aside to ``NAME.corrupt-<UTC time>`` (never overwritten, never deleted),
  logged once and kept in ``restore_faults``;
- a write that fails (full disk, read-only or missing directory, permissions) leaves the
  previous record as it was and is kept in ``write_faults`` until a later write of that
  record succeeds; it is logged once per distinct reason.
``report(stats, notes)`` puts both into a Node's health (``journal/*`` stats and notes).

A Journal with no directory (``Journal(None)``) keeps nothing and reports "off": what tests
of a service's logic use.
"""

from __future__ import annotations

import errno
import logging
import os
import threading
import time
import zlib
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from common.codec import pack, unpack
from common.errors import WireError
from common.paths import user_data_dir

FORMAT = "farside.journal"
SUFFIX = ".journal"
MAX_RECORD_BYTES = 4 * 1024 * 1024  # a record this large is not ours; refused before reading it all
_HEADER_KEYS = {"format", "record", "version", "written_ns", "crc32", "body"}

log = logging.getLogger("farside.journal")


def default_state_dir(site: str) -> Path:
    """Where a site keeps its services' journals unless told otherwise (``--state-dir``)."""
    return user_data_dir() / "state" / site


@dataclass(frozen=True)
class Restored:
    """A record read back at start: its value, the version it was written with, and when."""

    body: Any
    version: int
    written_ns: int

    def age_s(self, now_ns: int | None = None) -> float:
        return ((time.time_ns() if now_ns is None else now_ns) - self.written_ns) / 1e9


class CorruptRecord(ValueError):
    """A record file that does not read as a journal record of the expected kind."""


def _os_reason(exc: OSError) -> str:
    """``ENOSPC (No space left on device)``: the name an operator can look up, and its words."""
    name = errno.errorcode.get(exc.errno or 0, "")
    return f"{name} ({exc.strerror})" if name and exc.strerror else str(exc)


def write_all(fd: int, data: bytes) -> None:
    """The write boundary (tests inject disk faults here): all of ``data`` or an OSError."""
    view = memoryview(data)
    while view:
        view = view[os.write(fd, view) :]


def write_atomic(path: Path, data: bytes) -> None:
    """Replace ``path`` with ``data``, durably: temporary file, fsync, rename, fsync of the
    folder. Raises OSError; the old file is then untouched and no temporary file is left."""
    temporary = path.with_name(f".{path.name}.{os.getpid()}.{threading.get_ident()}.tmp")
    try:
        fd = os.open(temporary, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
        try:
            write_all(fd, data)
            os.fsync(fd)
        finally:
            os.close(fd)
        os.replace(temporary, path)
    except OSError:
        try:
            temporary.unlink(missing_ok=True)
        except OSError:
            pass  # a read-only folder: nothing was created there either
        raise
    folder = os.open(path.parent, os.O_RDONLY | os.O_DIRECTORY)
    try:
        os.fsync(folder)  # the rename itself survives a power cut
    finally:
        os.close(folder)


def encode_record(record: str, version: int, body: Any, *, written_ns: int | None = None) -> bytes:
    inner = pack(body)
    return pack(
        {
            "format": FORMAT,
            "record": record,
            "version": version,
            "written_ns": time.time_ns() if written_ns is None else written_ns,
            "crc32": zlib.crc32(inner),
            "body": inner,
        }
    )


def decode_record(data: bytes, record: str, max_version: int) -> Restored:
    """The record in ``data``, checked whole; CorruptRecord says what is wrong with it."""
    try:
        outer = unpack(data)
    except WireError as exc:
        raise CorruptRecord(f"not a journal record: {exc}") from None
    if not isinstance(outer, dict) or set(outer) != _HEADER_KEYS or outer["format"] != FORMAT:
        raise CorruptRecord("not a journal record (unknown layout)")
    if outer["record"] != record:
        raise CorruptRecord(f"holds record {outer['record']!r}, not {record!r}")
    version, written_ns, inner = outer["version"], outer["written_ns"], outer["body"]
    if not isinstance(version, int) or not 1 <= version <= max_version:
        raise CorruptRecord(f"version {version!r}: this service reads versions 1..{max_version}")
    if not isinstance(inner, bytes) or not isinstance(written_ns, int) or zlib.crc32(inner) != outer["crc32"]:
        raise CorruptRecord("checksum mismatch: the record was damaged on disk")
    try:
        return Restored(body=unpack(inner), version=version, written_ns=written_ns)
    except WireError as exc:
        raise CorruptRecord(f"body does not decode: {exc}") from None


class Journal:
    """One service's durable records (see the module's docstring). Thread-safe."""

    def __init__(self, directory: Path | str | None, *, logger: logging.Logger | None = None) -> None:
        self.directory = Path(directory) if directory else None
        self.log = logger or log
        self._lock = threading.Lock()
        self.write_faults: dict[str, str] = {}  # record -> why its last write failed
        self.restore_faults: dict[str, str] = {}  # record -> what was wrong with it, where it went
        self.writes = self.failed_writes = 0
        self._logged: set[str] = set()
        if self.directory is not None:
            try:
                self.directory.mkdir(parents=True, exist_ok=True)
            except OSError as exc:  # the writes will fail and say so; restoring may still work
                self._fault("*", f"cannot create the state directory {self.directory}: {_os_reason(exc)}")

    @property
    def enabled(self) -> bool:
        return self.directory is not None

    def _file(self, record: str) -> Path:
        if not record or "/" in record or record.startswith("."):
            raise ValueError(f"bad journal record name {record!r}")
        assert self.directory is not None
        return self.directory / f"{record}{SUFFIX}"

    # --- at start ----------------------------------------------------------------------

    def restore(self, record: str, *, version: int, parse: Callable[[Any], Any] | None = None) -> Restored | None:
        """The record as last written, or None (none yet, journal off, or unreadable: then
        it is renamed aside and the reason is in ``restore_faults``). ``parse`` turns the
        body into the caller's value (``Restored.body``); if it raises ValueError, TypeError,
        KeyError or IndexError, the record is unreadable like a damaged one."""
        if self.directory is None:
            return None
        file = self._file(record)
        try:
            if file.stat().st_size > MAX_RECORD_BYTES:
                raise CorruptRecord(f"{file.stat().st_size} bytes, over the {MAX_RECORD_BYTES} a record may hold")
            restored = decode_record(file.read_bytes(), record, version)
            if parse is None:
                return restored
            try:
                return replace(restored, body=parse(restored.body))
            except (ValueError, TypeError, KeyError, IndexError) as exc:
                raise CorruptRecord(f"not a valid {record} record: {exc}"[:300]) from None
        except FileNotFoundError:
            return None
        except OSError as exc:  # unreadable where it is: leave it, say so, start from memory
            self._note_restore(record, f"cannot read {file}: {_os_reason(exc)}; starting without it")
        except CorruptRecord as exc:
            self._note_restore(record, f"{file} is unreadable ({exc}); {self._set_aside(file)}")
        return None

    def _set_aside(self, file: Path) -> str:
        stamp = time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
        for n in range(1000):
            aside = file.with_name(f"{file.name}.corrupt-{stamp}" + (f"-{n}" if n else ""))
            try:
                os.link(file, aside)  # fails if ``aside`` exists: nothing kept aside is overwritten
                os.unlink(file)
                return f"kept aside as {aside.name}"
            except FileExistsError:
                continue
            except OSError:  # a filesystem without hard links: rename, to a name nothing holds
                if aside.exists():
                    continue
                try:
                    os.rename(file, aside)
                    return f"kept aside as {aside.name}"
                except OSError as exc:
                    return (
                        f"could not keep it aside ({_os_reason(exc)}); it is left in place and will not be overwritten"
                    )
        return "could not keep it aside (too many earlier copies); it is left in place"

    def _note_restore(self, record: str, reason: str) -> None:
        with self._lock:
            self.restore_faults[record] = reason
        self.log.error("journal: %s", reason)

    # --- while running ------------------------------------------------------------------

    def write(self, record: str, body: Any, *, version: int) -> bool:
        """Replace ``record`` with ``body``, durably. False (and the reason in
        ``write_faults``) if it could not be written: the caller holds it in memory only."""
        if self.directory is None:
            return False
        file = self._file(record)
        if record in self.restore_faults and file.exists():
            # An unreadable record that could not be set aside is never overwritten.
            self._fault(record, f"{file} was unreadable at start and is kept as it is; not written")
            return False
        try:
            data = encode_record(record, version, body)
            write_atomic(file, data)
        except OSError as exc:
            self._fault(record, f"cannot write {file}: {_os_reason(exc)}")
            return False
        with self._lock:
            self.writes += 1
            cleared = self.write_faults.pop(record, None)
            self.write_faults.pop("*", None)
        if cleared:
            self.log.info("journal: %s is written again", record)
            self._logged.discard(cleared)
        return True

    def _fault(self, record: str, reason: str) -> None:
        with self._lock:
            self.failed_writes += record != "*"
            self.write_faults[record] = reason
            first = reason not in self._logged
            self._logged.add(reason)
        if first:  # logged once per reason, not once per edit
            self.log.error("journal: %s; working from memory", reason)

    def fault(self, record: str) -> str:
        """Why ``record`` is not on disk right now ("" if it is, or the journal is off)."""
        with self._lock:
            return self.write_faults.get(record) or self.write_faults.get("*", "")

    # --- health --------------------------------------------------------------------------

    def status(self) -> str:
        """One line for the health: "ok", "off", or the faults with their reasons."""
        if self.directory is None:
            return "off: nothing is kept on disk"
        with self._lock:
            faults = [*self.write_faults.values(), *self.restore_faults.values()]
        return "ok" if not faults else "; ".join(faults)

    def report(self, stats: dict[str, float], notes: dict[str, str]) -> None:
        """Put the journal's state into a Node's health (``node.stats``, ``node.notes``)."""
        with self._lock:
            stats.update(
                {
                    "journal/ok": float(self.directory is not None and not self.write_faults),
                    "journal/writes": float(self.writes),
                    "journal/failed_writes": float(self.failed_writes),
                    "journal/restore_faults": float(len(self.restore_faults)),
                }
            )
        notes["journal"] = self.status()[:250]


def service_journal(state_dir: str, name: str, *, logger: logging.Logger | None = None) -> Journal:
    """Service ``name``'s journal in a site's state directory; ``state_dir`` "" keeps nothing
    (a service built by a test of its logic). Services get ``state_dir`` from ``--state-dir``."""
    return Journal(Path(state_dir) / name if state_dir else None, logger=logger)
