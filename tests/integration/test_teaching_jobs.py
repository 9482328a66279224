"""The teaching service under slow and hostile requests (issue 21), over a real Zenoh session.

A plan runs on a lane of its own within a time budget, so a Save or an edit is answered
while it runs; every way a path enters gets the same checks; files stay in their own
directory and a foreign file is never replaced; the XML import refuses any DTD.
"""

from __future__ import annotations

import json
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from common.keys import Keys
from common.messages import ImuButtons, PathEdit, Reply, StopRequest, TaughtPath, TeachCommand, encode
from common.node import Node, wait_for
from common.zenoh_session import ZenohConfig, open_session
from local_site.teaching import program_io
from local_site.teaching.service import TeachingConfig, TeachingService
from local_site.teaching.taught_path import MAX_POINTS, TOOL_DOWN_WXYZ, TaughtPoint
from local_site.teaching.taught_path import TaughtPath as PathValue
from tests.integration.test_fuzz_local_handlers import Q0, arm_state, camera_above_table, table_frames

BUDGET_S = 2.0


@dataclass
class Served:
    svc: TeachingService
    client: Node
    files: Path
    published: list[TaughtPath]

    def command(self, command: str, **kw: object) -> Reply:
        return self.client.request(self.client.keys.teach_command, TeachCommand(command=command, **kw), timeout_s=20.0)

    def edit(self, **kw: object) -> Reply:
        return self.client.request(self.client.keys.teach_edit, PathEdit(**kw), timeout_s=5.0)

    def set_path(self, positions_m: np.ndarray) -> None:
        with self.svc._lock:
            self.svc._accept(
                PathValue(tuple(TaughtPoint(position_m=p) for p in positions_m), self.svc.path.revision + 1)
            )


def zigzag(n: int) -> np.ndarray:
    """``n`` reachable points over the table, 10 cm apart in x: slow to plan (seconds per 100)."""
    return np.array([[0.32 + 0.1 * (i % 2), -0.12 + 0.24 * i / max(n - 1, 1), 0.2] for i in range(n)])


def ready_teaching(node: Node, **settings: object) -> TeachingService:
    """The teaching service with a registered camera over a table, depth frames and an arm
    state, as if the sites had been up a while (clicks and plans work at once)."""
    svc = TeachingService(node, TeachingConfig(**settings))
    view = svc.views["main"]
    view.base_from_camera = camera_above_table()
    view.recent.extend(table_frames(3))
    svc.robot._on_arm_state(arm_state(Q0))
    return svc


@pytest.fixture
def served(tmp_path: Path) -> Iterator[Served]:
    files = tmp_path / "files"
    with open_session(ZenohConfig(mode="peer")) as session:
        keys = Keys(f"jobs{time.time_ns() % 10**9}")
        with (
            Node(session, keys=keys, site="local", name="teaching") as node,
            Node(session, keys=keys, site="local", name="operator") as client,
        ):
            svc = ready_teaching(node, files_dir=str(files), plan_budget_s=BUDGET_S)
            published: list[TaughtPath] = []
            client.subscribe(keys.teach_path, TaughtPath, published.append)
            yield Served(svc, client, files, published)
            svc.close(wait=True)


def test_a_save_and_an_edit_are_answered_while_a_long_plan_runs(served: Served) -> None:
    served.set_path(zigzag(MAX_POINTS))
    answers: dict[str, tuple[Reply, float]] = {}

    def simulate() -> None:
        answers["simulate"] = (served.command("simulate"), time.monotonic())

    planning = threading.Thread(target=simulate)
    planning.start()
    assert wait_for(lambda: served.svc._plan_slot.locked(), 5.0), "the plan never started"
    saved = served.command("save", path="during.json")
    saved_at = time.monotonic()
    second = served.command("simulate")
    deleted = served.edit(op="delete", index=0)
    planning.join(timeout=30.0)

    assert saved.ok, saved.reason
    assert (served.files / "during.json").exists()
    assert not second.ok and "still planning" in second.reason, second.reason  # one plan at a time, by rule
    assert deleted.ok, deleted.reason
    reply, done_at = answers["simulate"]
    assert saved_at < done_at, "the save waited for the plan"
    # The 200-point zigzag needs far longer than the budget: refused with the reason, not planned for a minute.
    assert not reply.ok and f"budget of {BUDGET_S:g} s" in reply.reason, reply.reason
    assert wait_for(lambda: served.published and "not planned" in served.published[-1].status, 3.0)


def test_execute_refuses_a_path_other_than_the_one_shown(served: Served) -> None:
    served.set_path(zigzag(2))
    shown = served.svc.path.revision
    assert served.edit(op="delete", index=1).ok  # the path moves on after the operator looked
    reply = served.command("execute", revision=shown)
    assert not reply.ok and f"revision {shown}, now {shown + 1}" in reply.reason, reply.reason


def test_a_loaded_file_gets_the_checks_a_click_gets(served: Served) -> None:
    before = served.svc.path
    point = {"position_m": [0.4, 0.0, 0.2], "quat_wxyz": TOOL_DOWN_WXYZ.tolist()}
    doc = {"schema": program_io.SCHEMA, "version": 1, "speed_scale": 1.0, "metadata": {}, "points": [point] * 10_000}
    served.files.joinpath("huge.json").write_text(json.dumps(doc, separators=(",", ":")))  # compact: under the size cap
    reply = served.command("load", path="huge.json")
    assert not reply.ok and f"1..{MAX_POINTS} points, got 10000" in reply.reason, reply.reason
    served.files.joinpath("huger.json").write_text(json.dumps({**doc, "points": [point] * 20_000}))
    reply = served.command("load", path="huger.json")
    assert not reply.ok and f"exceeds {program_io.MAX_FILE_BYTES}" in reply.reason, reply.reason  # before parsing

    far = program_io.SavedPath(np.array([[0.4, 0.0, 0.2], [10.0, 0.0, 0.2]]), np.tile(TOOL_DOWN_WXYZ, (2, 1)))
    program_io.save_json(served.files / "far.json", far)
    reply = served.command("load", path="far.json")
    assert not reply.ok and "point 1 at (10000, 0, 200) mm is out of reach" in reply.reason, reply.reason
    assert served.svc.path is before  # nothing half-loaded


def test_every_path_the_service_accepts_fits_its_published_message(served: Served) -> None:
    served.set_path(zigzag(MAX_POINTS))
    served.svc.status = "x" * 5000  # a status longer than the wire allows is cut, not a refused publish
    assert len(encode(served.svc._path_message(served.svc.path))) <= TaughtPath.MAX_BYTES
    served.svc.publish_path()
    assert wait_for(lambda: served.published and len(served.published[-1].positions_m) == MAX_POINTS, 3.0)


def test_save_never_replaces_a_foreign_file_and_names_are_json_or_xml(served: Served) -> None:
    served.set_path(zigzag(2))
    victim = served.files / "victim.json"
    victim.write_text("not a path: the user's own file\n")
    reply = served.command("save", path="victim.json")
    assert not reply.ok and "is not a path file" in reply.reason, reply.reason
    assert victim.read_text() == "not a path: the user's own file\n"
    assert served.command("save", path="victim.json", overwrite=True).ok  # said on purpose: replaced
    assert served.command("save", path="mine.json").ok and served.command("save", path="mine.json").ok  # ours: fine
    for name in ("probe.conf", ".bashrc", "path.xml"):
        reply = served.command("save", path=name)
        assert not reply.ok and "takes a .json file name" in reply.reason, reply.reason
    assert not (served.files / "probe.conf").exists()
    for command in ("save", "load"):  # a name longer than the file system allows: refused, not an OSError
        reply = served.command(command, path="a" * 300 + ".json")
        assert not reply.ok and "at most 255 bytes" in reply.reason, reply.reason


def test_the_default_files_directory_is_the_users_data_dir_not_the_launch_dir(monkeypatch, tmp_path: Path) -> None:
    monkeypatch.setenv("XDG_DATA_HOME", str(tmp_path / "data"))
    monkeypatch.chdir(tmp_path)
    with (
        open_session(ZenohConfig(mode="peer")) as session,
        Node(session, keys=Keys(f"jobsdir{time.time_ns() % 10**9}"), site="local", name="teaching") as node,
    ):
        svc = TeachingService(node, TeachingConfig())
        assert svc.files_dir == (tmp_path / "data" / "farside" / "teaching").resolve()
        assert svc.files_dir.is_dir()
        svc.close(wait=True)


@pytest.mark.parametrize("encoding", ["utf-8", "utf-16", "utf-16-be", "utf-32"])
def test_the_xml_import_refuses_a_dtd_in_any_encoding(served: Served, encoding: str) -> None:
    bomb = (
        f'<?xml version="1.0" encoding="{encoding.upper()}"?>'
        '<!DOCTYPE t [<!ENTITY a "aaaaaaaaaa"><!ENTITY b "&a;&a;&a;&a;&a;&a;&a;&a;&a;&a;">]>'
        "<trajectory>&b;</trajectory>"
    )
    served.files.joinpath("bomb.xml").write_bytes(bomb.encode(encoding))
    before = served.svc.path
    reply = served.command("import_xml", path="bomb.xml")
    # Refused for its DTD; or before expat reads any of it: UTF-16-BE declared without a
    # byte-order mark, or UTF-32, which expat does not read at all.
    assert not reply.ok and any(
        why in reply.reason
        for why in ("DOCTYPE / ENTITY declarations are not allowed", "encoding this reader refuses", "not well-formed")
    ), reply.reason
    if encoding in ("utf-8", "utf-16"):
        assert "DOCTYPE / ENTITY declarations are not allowed" in reply.reason
    assert served.svc.path is before


def test_the_handheld_stop_button_stops_a_running_program(served: Served) -> None:
    """The device's stop press pauses attitude teaching and, while a program of ours runs,
    sends the robot's STOP (answered here by a queryable standing for the driver)."""
    stops: list[StopRequest] = []
    served.client.serve(
        served.client.keys.stop, StopRequest, lambda m: stops.append(m) or Reply(ok=True, reason="arm holding")
    )
    buttons = served.client.publisher(served.client.keys.imu_buttons, drop=False)
    buttons.put(ImuButtons(held=[], pressed=["stop"]))
    assert wait_for(lambda: served.svc._paused.is_set(), 3.0)
    assert not wait_for(lambda: stops, 0.5), "no program ran, yet the robot was stopped"
    served.svc.executing = "teach-1-abc"
    buttons.put(ImuButtons(held=[], pressed=["stop"]))
    assert wait_for(lambda: stops, 3.0) and "handheld" in stops[0].reason
