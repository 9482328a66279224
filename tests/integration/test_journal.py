"""The journal: records survive a restart whole, a damaged one is kept aside and reported,
and a disk that refuses writes is reported with its reason while the caller goes on."""

from __future__ import annotations

import errno
import os
import subprocess
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from common import journal
from common.journal import Journal, decode_record, encode_record


def test_a_record_reads_back_as_written_with_its_version_and_age(tmp_path: Path) -> None:
    body = {"points": np.arange(12.0).reshape(4, 3), "revision": 7, "note": "weld"}
    assert Journal(tmp_path / "svc").write("path", body, version=1)
    restored = Journal(tmp_path / "svc").restore("path", version=1)  # a new process: a new Journal
    assert restored is not None and restored.version == 1
    assert np.array_equal(restored.body["points"], body["points"]) and restored.body["revision"] == 7
    assert 0 <= restored.age_s() < 60
    assert [p.name for p in (tmp_path / "svc").iterdir()] == ["path.journal"]  # no temporary file left


def test_a_later_write_replaces_the_record_and_nothing_is_restored_from_an_empty_dir(tmp_path: Path) -> None:
    j = Journal(tmp_path)
    assert j.restore("path", version=1) is None and j.status() == "ok"
    j.write("path", [1], version=1)
    j.write("path", [1, 2], version=1)
    assert Journal(tmp_path).restore("path", version=1).body == [1, 2]


def test_without_a_directory_nothing_is_kept_and_it_says_so() -> None:
    j = Journal(None)
    assert not j.write("path", [1], version=1) and j.restore("path", version=1) is None
    stats, notes = {}, {}
    j.report(stats, notes)
    assert notes["journal"].startswith("off") and stats["journal/ok"] == 0.0


@pytest.mark.parametrize("damage", ["truncated", "flipped", "garbage", "newer", "other_record"])
def test_a_damaged_record_is_kept_aside_reported_and_never_overwritten(tmp_path: Path, damage: str) -> None:
    file = tmp_path / "path.journal"
    good = encode_record("path", 1, {"revision": 3})
    data = {
        "truncated": good[: len(good) // 2],
        "flipped": good[:-3] + bytes([good[-3] ^ 0xFF]) + good[-2:],
        "garbage": b"\x00not msgpack at all\xff" * 10,
        "newer": encode_record("path", 2, {"revision": 3}),
        "other_record": encode_record("imu_calibration", 1, {}),
    }[damage]
    file.write_bytes(data)
    j = Journal(tmp_path)
    assert j.restore("path", version=1) is None
    aside = [p for p in tmp_path.iterdir() if p.name.startswith("path.journal.corrupt-")]
    assert len(aside) == 1 and aside[0].read_bytes() == data  # kept, byte for byte
    assert "unreadable" in j.status() and aside[0].name in j.status()
    stats, notes = {}, {}
    j.report(stats, notes)
    assert stats["journal/restore_faults"] == 1.0 and aside[0].name in notes["journal"]
    # The service goes on: a new record is written beside the one kept aside.
    assert j.write("path", {"revision": 4}, version=1)
    assert Journal(tmp_path).restore("path", version=1).body == {"revision": 4}
    assert aside[0].read_bytes() == data


def test_a_second_damaged_record_does_not_replace_the_first_one_kept_aside(tmp_path: Path) -> None:
    for n in range(2):
        (tmp_path / "path.journal").write_bytes(b"broken %d" % n)
        Journal(tmp_path).restore("path", version=1)
    kept = sorted(p.read_bytes() for p in tmp_path.iterdir() if ".corrupt-" in p.name)
    assert kept == [b"broken 0", b"broken 1"]


def test_decode_refuses_what_is_not_a_record() -> None:
    with pytest.raises(journal.CorruptRecord, match="version"):
        decode_record(encode_record("path", 0, {}), "path", 1)


def _fail_with(code: int):
    def write_all(fd: int, data: bytes) -> None:
        raise OSError(code, os.strerror(code))

    return write_all


def test_a_full_disk_at_the_write_is_reported_and_the_old_record_stays(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    j = Journal(tmp_path)
    assert j.write("path", {"revision": 1}, version=1)
    monkeypatch.setattr(journal, "write_all", _fail_with(errno.ENOSPC))
    assert not j.write("path", {"revision": 2}, version=1)
    assert "ENOSPC" in j.fault("path") and "No space left" in j.status()
    stats, notes = {}, {}
    j.report(stats, notes)
    assert stats["journal/ok"] == 0.0 and stats["journal/failed_writes"] == 1.0 and "ENOSPC" in notes["journal"]
    assert Journal(tmp_path).restore("path", version=1).body == {"revision": 1}
    assert [p.name for p in tmp_path.iterdir()] == ["path.journal"]  # the temporary file went
    monkeypatch.undo()  # space again: the next write goes through and the fault clears
    assert j.write("path", {"revision": 3}, version=1) and j.fault("path") == "" and j.status() == "ok"


def test_a_directory_that_cannot_be_made_is_reported(tmp_path: Path) -> None:
    (tmp_path / "file").write_text("")
    j = Journal(tmp_path / "file" / "svc")  # a file where the folder should be
    assert not j.write("path", [1], version=1)
    assert "ENOTDIR" in j.fault("path") or "ENOTDIR" in j.status()


# --- real filesystems that refuse: a tiny tmpfs, and a read-only one (needs root) ----------


@pytest.fixture
def tmpfs(tmp_path: Path) -> Iterator[Path]:
    mount = tmp_path / f"tmpfs-{uuid.uuid4().hex[:6]}"
    mount.mkdir()
    if (
        os.geteuid() != 0
        or subprocess.run(
            ["mount", "-t", "tmpfs", "-o", "size=64k", "tmpfs", str(mount)], capture_output=True
        ).returncode
        != 0
    ):
        pytest.skip("mounting a tmpfs needs root (CAP_SYS_ADMIN)")
    try:
        yield mount
    finally:
        subprocess.run(["umount", "-l", str(mount)], check=False)


def test_a_really_full_disk_is_reported_with_enospc(tmpfs: Path) -> None:
    j = Journal(tmpfs / "svc")
    assert j.write("path", {"revision": 1}, version=1)
    big = np.zeros(64 * 1024 // 8 + 1)  # more than the whole filesystem
    assert not j.write("path", {"revision": 2, "filler": big}, version=1)
    assert "ENOSPC" in j.fault("path")
    assert Journal(tmpfs / "svc").restore("path", version=1).body == {"revision": 1}
    assert sorted(p.name for p in (tmpfs / "svc").iterdir()) == ["path.journal"]


def test_a_read_only_state_directory_is_reported_and_restoring_still_works(tmpfs: Path) -> None:
    assert Journal(tmpfs / "svc").write("path", {"revision": 1}, version=1)
    subprocess.run(["mount", "-o", "remount,ro", str(tmpfs)], check=True)
    j = Journal(tmpfs / "svc")
    assert j.restore("path", version=1).body == {"revision": 1}
    assert not j.write("path", {"revision": 2}, version=1)
    assert "EROFS" in j.fault("path") and "Read-only" in j.status()
