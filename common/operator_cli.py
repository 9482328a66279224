"""``farside register``, ``farside teach`` and ``farside status``: the operator's commands
from a terminal.

A thin Zenoh client of the local site's router: it sends the same messages the console
and the scenario operators send, prints the service's answer, and exits non-zero when the
request was refused (``status``: when a service reports a fault in its notes, e.g. a journal
that cannot keep what the operator did). With ``--rerun`` it also logs what it got (the registration result,
the taught path) into the recording, e.g. the one the sites log into (``--rerun-id``).
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from common.keys import Keys
from common.messages import (
    PathEdit,
    RegistrationRequest,
    RegistrationResult,
    Reply,
    ServiceHealth,
    TaughtPath,
    TeachCommand,
)
from common.node import Node, wait_for
from common.rerun import RerunSpec, add_rerun_flags
from common.rerun.launcher import RerunLauncher
from common.rerun.stream import RerunLog
from common.zenoh_session import ZenohConfig, open_session

EDIT_OPS = ("add", "insert", "move", "delete", "reorder", "clear")
COMMANDS = {
    "calibrate-imu": "calibrate_imu",
    "teach-attitude": "teach_attitude",
    "simulate": "simulate",
    "execute": "execute",
    "save": "save",
    "load": "load",
    "export-xml": "export_xml",
    "import-xml": "import_xml",
}


def add_parsers(sub: argparse._SubParsersAction, default_connect: str) -> None:
    reg = sub.add_parser("register", help="run the online camera registration and print the result")
    reg.add_argument("--camera", action="append", help="camera to register (default: all the service knows)")
    teach = sub.add_parser("teach", help="edit the taught path, run attitude teaching, simulate, execute")
    teach.add_argument("action", choices=(*EDIT_OPS, *COMMANDS, "show"))
    teach.add_argument("file", nargs="?", default="", help="for save, load, export-xml, import-xml")
    teach.add_argument("--camera", default="main")
    teach.add_argument("--u", type=float, default=0.0, help="pixel column of the click")
    teach.add_argument("--v", type=float, default=0.0, help="pixel row of the click")
    teach.add_argument("--index", type=int, default=-1)
    teach.add_argument("--order", default="", help="new order for reorder, e.g. 2,0,1")
    teach.add_argument(
        "--overwrite", action="store_true", help="save/export-xml: replace a file that is not a path file"
    )
    teach.add_argument(
        "--revision",
        type=int,
        default=-1,
        help="simulate/execute: only if the path is still at this revision (see teach show)",
    )
    status = sub.add_parser(
        "status", help="every service's health: alive, CPU, and any fault it reports (journal, a task to confirm)"
    )
    status.add_argument("--listen", type=float, default=3.0, help="seconds to gather health (sent once a second)")
    for p in (reg, teach, status):
        p.add_argument("--connect", default=default_connect, help="the local site's router")
        p.add_argument("--robot", default="youbot")
        p.add_argument("--timeout", type=float, default=60.0, help="seconds to wait for an answer")
        add_rerun_flags(p)


def _print_reply(reply: Reply) -> int:
    print(("ok: " if reply.ok else "refused: ") + reply.reason)
    return 0 if reply.ok else 1


def run(args: argparse.Namespace, rerun_spec: RerunSpec) -> int:
    name = f"cli_{args.command}"
    launcher = RerunLauncher(rerun_spec, cameras=(), name=name, send_blueprint=False)
    with (
        launcher,
        RerunLog(launcher.child, process=name) as rerun,
        open_session(ZenohConfig(mode="client", connect=(args.connect,)), wait_s=5.0) as session,
        Node(session, keys=Keys(args.robot), site="local", name=name, rerun=rerun) as node,
    ):
        return {"register": register, "teach": teach, "status": status}[args.command](node, args)


def status(node: Node, args: argparse.Namespace) -> int:
    """Each service's health as heard for ``--listen`` seconds, with its notes in words; exit 1
    if a service's journal is at fault (the disk full, read-only, a record kept aside)."""
    seen: dict[str, ServiceHealth] = {}
    node.subscribe(f"{node.keys.root}/health/**", ServiceHealth, lambda m: seen.__setitem__(f"{m.site}/{m.service}", m))
    time.sleep(min(args.listen, args.timeout))
    if not seen:
        print("no service health heard: is a site running?")
        return 1
    faults = 0
    for name, health in sorted(seen.items()):
        refused = sum(health.rejected.values())
        print(f"{name:32s} cpu {health.stats.get('cpu_percent', float('nan')):5.1f} %  refused {refused}")
        for what, note in sorted(health.notes.items()):
            print(f"    {what}: {note}")
        journal = health.notes.get("journal", "ok")
        faults += journal != "ok" and not journal.startswith("off")
    return 1 if faults else 0


def register(node: Node, args: argparse.Namespace) -> int:
    results: dict[str, RegistrationResult] = {}
    node.subscribe(
        f"{node.keys.root}/registration/camera/*", RegistrationResult, lambda m: results.__setitem__(m.camera, m)
    )
    sent_ns = time.time_ns()
    reply = node.request(node.keys.registration_run, RegistrationRequest(cameras=args.camera or []), timeout_s=10.0)
    if not reply.ok:
        return _print_reply(reply)
    print(f"registration {reply.request_id} started")
    mine = lambda: [r for r in results.values() if r.stamp_ns > sent_ns and reply.request_id in r.reason]  # noqa: E731
    wait_for(lambda: mine() and (not args.camera or len(mine()) >= len(args.camera)), args.timeout, period_s=0.2)
    for r in mine():
        node.rerun.registration(r)
        translation = np.round(r.base_from_camera[:3, 3], 4).tolist()
        print(
            f"{r.camera}: {'ok' if r.ok else 'refused'}: {r.reason}; rms {r.rms_mm:.2f} mm; base_from_camera t = {translation} m"
        )
    return 0 if mine() and all(r.ok for r in mine()) else 1


def teach(node: Node, args: argparse.Namespace) -> int:
    if args.action == "show":
        paths: list[TaughtPath] = []
        node.subscribe(node.keys.teach_path, TaughtPath, paths.append)
        if not wait_for(lambda: paths, min(args.timeout, 5.0)):
            print("no taught path: is the teaching service running?")
            return 1
        path = paths[-1]
        node.rerun.taught_path(path.positions_m)
        print(f"revision {path.revision}, speed x{path.speed_scale:.2f}, {path.status}")
        for i, (p, q, r) in enumerate(zip(path.positions_m, path.quats_wxyz, path.attitude_residual_deg)):
            print(
                f"{i:3d}  xyz {np.round(p * 1000, 1).tolist()} mm  q(wxyz) {np.round(q, 4).tolist()}  residual {r:.1f} deg"
            )
        return 0
    if args.action in EDIT_OPS:
        order = [int(x) for x in args.order.split(",")] if args.order else []
        edit = PathEdit(op=args.action, camera=args.camera, u=args.u, v=args.v, index=args.index, order=order)
        return _print_reply(node.request(node.keys.teach_edit, edit, timeout_s=args.timeout))
    command = TeachCommand(
        command=COMMANDS[args.action], path=args.file, overwrite=args.overwrite, revision=args.revision
    )
    return _print_reply(node.request(node.keys.teach_command, command, timeout_s=args.timeout))
