"""The ``farside`` command: run the remote site, the local site, or both with a check."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import sys
import threading
from pathlib import Path

from common import operator_cli
from common.heartbeat import publish_heartbeats
from common.journal import default_state_dir
from common.keys import Keys
from common.processes import free_port
from common.service_main import setup_logging
from common.signals import stop_on_signals
from common.impairment.profile import ImpairmentProfile, parse_profile
from common.impairment.proxy import parse_hostport
from common.security.certs import CertDir
from common.security.site import beyond_loopback, make_secure_dir, router_settings
from common.rerun import add_rerun_flags, parse_rerun
from common.rerun.launcher import RerunLauncher, cameras_of, demo_rerun_spec
from common.paths import DEPLOY_DIR
from common.supervisor import SettingsRefused, SiteSpec, Supervisor, load_site, with_overrides
from common.impairment.for_link import link_proxy, through
from common.config_export import export_config
from common.zenoh_session import LINKS, ZenohConfig, link_endpoint, open_session, readdress, split_endpoint
from common.zenoh_session import link_lease_ms
from common.linked_sites import worst_one_way_ms

log = logging.getLogger("farside")

DEFAULT_REMOTE_LISTEN = "tcp/0.0.0.0:7447"
DEFAULT_LOCAL_LISTEN = "tcp/127.0.0.1:7448"


def local_endpoint(listen: str) -> str:
    """The endpoint a process on the same host uses to reach a router listening on ``listen``."""
    for wildcard in ("0.0.0.0", "[::]"):
        listen = listen.replace(f"/{wildcard}:", "/127.0.0.1:")
    return listen


def impairment_for(args: argparse.Namespace) -> ImpairmentProfile | None:
    """The --impair profile (seeded by --seed), or None; a bad profile is a ValueError."""
    if not getattr(args, "impair", None):
        return None
    return dataclasses.replace(parse_profile(args.impair), seed=args.seed)


def run_site(site: str, args: argparse.Namespace) -> int:
    """Open this site's router, then supervise its services until stopped.

    With --impair, a user-space impairment proxy sits on this site's end of the link
    between the two routers: on the local site between its router and the remote one, on
    the remote site in front of its router's public endpoint (its own services still
    reach the router directly, unimpaired). Impair one side only, or the delays add up.
    """
    spec = with_overrides(load_site(Path(args.config) if args.config else DEPLOY_DIR / f"{site}_site.toml"), args.set)
    listen = tuple(args.listen) if args.listen else spec.listen
    connect = tuple(args.connect) if getattr(args, "connect", None) else spec.connect
    if site == "local" and not connect and not beyond_loopback(listen):
        raise ValueError(
            "farside local needs --connect ENDPOINT (the remote site's router, or a relay's), "
            "or a --listen endpoint beyond loopback for a robot that dials out"
        )
    if not listen:
        raise ValueError(f"farside {site} needs a --listen endpoint for its services")
    profile = impairment_for(args)
    certs = CertDir(Path(args.secure)) if getattr(args, "secure", None) else None
    if certs is None:
        check_clear_listen(site, listen, insecure=args.insecure)
    extra: dict[str, object] = {}
    # The link between the sites, over --link (else each endpoint's own scheme); TLS (tls/ or
    # quic/) with --secure. Whichever site dials (the local one; the robot when it dials out;
    # both to a relay), its --connect endpoints are the link; the remote's listeners are, and
    # the local site's beyond loopback (a robot dials in there).
    link, secure = getattr(args, "link", None), certs is not None
    if site == "remote":
        listen = tuple(link_endpoint(e, link, secure=secure) for e in listen)
    else:  # beyond loopback: where a robot dials in (TLS with --secure; the local ACL admits only it)
        listen = tuple(link_endpoint(e, link, secure=secure) if beyond_loopback((e,)) else e for e in listen)
    connect = tuple(link_endpoint(e, link, secure=secure) for e in connect)
    if certs is not None:  # services stay on loopback TCP
        extra = router_settings(
            site, certs, Keys(spec.robot)
        )  # a missing identity file fails here, before anything starts
    with contextlib.ExitStack() as stack:
        services_endpoint = local_endpoint(listen[0])
        if profile is not None and connect:  # on the way out, to the router this site dials
            proxy = stack.enter_context(link_proxy(connect[0], listen=("127.0.0.1", 0), profile=profile))
            log.info("%s site: link to %s impaired by %s", site, connect[0], profile.describe())
            connect = (through(proxy, connect[0]),)
        elif profile is not None:
            _, host, port, _ = split_endpoint(listen[0])
            private = readdress(listen[0], "127.0.0.1", free_port())
            proxy = stack.enter_context(link_proxy(private, listen=parse_hostport(f"{host}:{port}"), profile=profile))
            listen, services_endpoint = (private,), private
            log.info("remote site: link impaired by %s in front of %s", profile.describe(), listen[0])
        if not services_endpoint.startswith("tcp/") or beyond_loopback((services_endpoint,)):
            # The first listener is the link (TLS, UDP, or beyond loopback where a robot dials
            # in): the site's own services reach the router on a loopback plain-TCP listener
            # (the one the remote's ACL trusts in secure mode): the first such one given, or a new one.
            services_endpoint = next((e for e in listen if e.startswith("tcp/") and not beyond_loopback((e,))), "")
            if not services_endpoint:
                services_endpoint = f"tcp/127.0.0.1:{free_port()}"
                listen = (*listen, services_endpoint)
        if certs is not None:
            log.info("%s site: secure, TLS with certificates from %s", site, certs.path)
        return _serve_site(site, args, spec, listen, connect, services_endpoint, extra)


def check_clear_listen(site: str, listen: tuple[str, ...], *, insecure: bool) -> None:
    """Refuse plain listeners beyond loopback (ValueError), unless --insecure (then warn, every start).

    Whoever reaches such a port joins the site's router with no identity and no access
    control, and so can command the robot; Redis's protected mode and Jupyter's token
    make the same default.
    """
    open_ = beyond_loopback(listen)
    if not open_:
        return
    if not insecure:
        raise ValueError(
            f"refusing to listen on {', '.join(open_)}: beyond loopback without TLS, anyone who reaches the port "
            f"could command the robot. Make certificates with `farside certs DIR` and run `farside {site} --secure DIR` "
            "(common/security/README.md), listen on loopback (tcp/127.0.0.1:PORT), or pass --insecure on a network you trust"
        )
    log.warning(
        "%s site: --insecure: listening in the clear beyond loopback on %s; anyone who reaches it can "
        "command the robot (use --secure DIR)",
        site,
        ", ".join(open_),
    )


def _serve_site(
    site: str,
    args: argparse.Namespace,
    spec: SiteSpec,
    listen: tuple[str, ...],
    connect: tuple[str, ...],
    services_endpoint: str,
    extra: dict[str, object] | None = None,
) -> int:
    profile = impairment_for(args)
    zconf = ZenohConfig(
        mode="router",
        listen=listen,
        connect=connect,
        config_file=Path(args.zenoh_config) if args.zenoh_config else spec.zenoh_config,
        extra=extra or {},
        lease_ms=args.link_lease_ms or link_lease_ms(worst_one_way_ms(profile) if profile else 0.0),
    )
    stop = stop_on_signals()
    rerun = RerunLauncher(
        parse_rerun(args.rerun, args.rerun_id),
        cameras=cameras_of([s.settings for s in spec.services]),
        name=f"{site}-launcher",
        send_blueprint=not args.rerun_no_blueprint,
    )
    with rerun, open_session(zconf) as session:
        log.info(
            "%s site: router listening on %s%s",
            site,
            ", ".join(listen),
            f", connected to {', '.join(connect)}" if connect else "",
        )
        beats = None
        if site == "local":  # the operator's presence, watched by the robot side
            beats = threading.Thread(target=publish_heartbeats, args=(session, Keys(spec.robot), stop), daemon=True)
            beats.start()
        state_dir = Path(args.state_dir) if getattr(args, "state_dir", None) else default_state_dir(site)
        log.info("%s site: state directory %s", site, state_dir)
        Supervisor(
            spec,
            router_endpoint=services_endpoint,
            seed=args.seed,
            log_level=args.log_level,
            extra_args=(*rerun.child.args(), "--state-dir", str(state_dir)),
            set_by_operator=frozenset(item.partition(".")[0] for item in args.set),
        ).run(stop)
        if beats is not None:
            beats.join(timeout=1.0)
    return 0


def _site_flags(p: argparse.ArgumentParser, *, listen_help: str) -> None:
    p.add_argument("--listen", action="append", help=listen_help)
    p.add_argument("--config", help="site file (default deploy/<site>_site.toml)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 file for this site's router (overrides the site file)")
    p.add_argument("--seed", type=int, default=0, help="seed for everything random (depth noise)")
    _impair_flag(p)
    _rerun_flags(p)
    _secure_flag(p)
    _link_flag(p)
    p.add_argument(
        "--insecure",
        action="store_true",
        help="allow a plain (not TLS) --listen endpoint beyond loopback: no authentication, no access "
        "control; only on a network you trust (logged as a warning at every start)",
    )
    p.add_argument(
        "--link-lease-ms",
        type=int,
        metavar="MS",
        help="the lease this site's router announces: a link silent that long is closed (default 1000 ms, "
        "or six round trips of the --impair profile; a satellite link needs ~4000: one TCP retransmission "
        "stalls it for a round trip or more)",
    )
    p.add_argument(
        "--state-dir",
        metavar="DIR",
        help="where this site's services journal what the operator did (taught path, registrations, "
        "calibration), restored when a service restarts (default: <user data dir>/farside/state/<site>)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SERVICE.KEY=VALUE",
        help="override one service setting, VALUE in JSON (e.g. camera_main.fps=15)",
    )


def _rerun_flags(p: argparse.ArgumentParser, *, default_help: str = "off") -> None:
    add_rerun_flags(p, default_help=default_help)
    # A launcher above this one (the demo) sends the blueprint itself.
    p.add_argument("--rerun-no-blueprint", action="store_true", help=argparse.SUPPRESS)


def _impair_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--impair",
        metavar="PROFILE",
        help="impair the link between the sites: a name from deploy/impairment_profiles.toml "
        "(lan, wifi, lte, satellite, lossy, congested, ...) or e.g. latency=120ms,jitter=30ms,loss=5%%,rate=20mbit; "
        "per direction: to_remote:latency=50ms;to_local:rate=5mbit",
    )


def _link_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--link",
        choices=LINKS,
        help="the link between the sites: tcp (tls/ with --secure), udp (Zenoh's reliable UDP, a stream "
        "per priority; quic/ with --secure) or quic (UDP with TLS, needs --secure); default: the "
        "endpoint's own scheme",
    )


def _secure_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument(
        "--secure",
        metavar="DIR",
        help="TLS with mutual authentication between the sites and access control on the remote "
        "router, with the certificates made by `farside certs DIR`",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="farside", description="Teleoperate a robot across a network.")
    parser.add_argument("--log-level", default="info")
    sub = parser.add_subparsers(dest="command", required=True)

    remote = sub.add_parser("remote", help="run the remote site (robot, simulator, cameras)")
    _site_flags(
        remote, listen_help=f"router endpoint to listen on (default from the site file, {DEFAULT_REMOTE_LISTEN})"
    )
    remote.add_argument(
        "--connect",
        action="append",
        help="dial out instead of (or beside) listening: the operator's router (farside local --listen) "
        "or a relay's (farside relay), e.g. tcp/203.0.113.5:7447",
    )

    local = sub.add_parser("local", help="run the local site (operator side)")
    local.add_argument("--connect", action="append", help="the remote site's router endpoint, e.g. tcp/10.0.0.2:7447")
    _site_flags(local, listen_help=f"endpoint for this site's services (default {DEFAULT_LOCAL_LISTEN})")

    demo = sub.add_parser("demo", help="both sites on this machine, then a scripted check and a report")
    demo.add_argument("--duration", type=float, help="seconds to run (default: until Ctrl-C)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--report", help="write the JSON report here")
    demo.add_argument(
        "--scenario",
        default="check",
        choices=("check", "weld-path", "pick-place", "drive"),
        help="what the simulated operator does (default: the foundation check)",
    )
    demo.add_argument(
        "--clutter",
        choices=("easy", "medium", "hard"),
        default="easy",
        help="pick-place, drive: obstacles between the start and the objects (the goal)",
    )
    demo.add_argument(
        "--objects", type=int, default=3, choices=range(1, 5), help="pick-place: objects to pick and place"
    )
    demo.add_argument(
        "--disturb",
        action="append",
        choices=("slip", "nudge", "obstacle"),
        default=[],
        help="pick-place: disturbances, seeded (repeatable): slip = odometry drift (a few %% scale "
        "error and a yaw bias while moving), which the camera-corrected odometry must absorb; nudge = "
        "an object slides 3-4.5 cm once the base drives; obstacle = a box lands on the route ahead of the base",
    )
    _impair_flag(demo)
    _rerun_flags(
        demo, default_help="spawn where a display and viewer exist, else save to $TMPDIR/farside-demo-<time>.rrd"
    )
    _secure_flag(demo)
    _link_flag(demo)
    config = sub.add_parser("config", help="write out the shipped site files, Zenoh configs and systemd units to edit")
    config_sub = config.add_subparsers(dest="config_command", required=True)
    export = config_sub.add_parser(
        "export", help="copy them into DIR (then run a site with --config DIR/remote_site.toml)"
    )
    export.add_argument("dir", help="directory to write them to")
    export.add_argument("--force", action="store_true", help="replace files already in DIR")
    graph = sub.add_parser("graph", help="the services of both sites and the keys between them (common/wiring.py)")
    graph.add_argument(
        "--format",
        choices=("text", "mermaid", "table"),
        default="text",
        help="text, a Mermaid flowchart, or the README table",
    )
    relay = sub.add_parser("relay", help="a plain router both sites dial, for when neither can reach the other")
    relay.add_argument(
        "--listen", action="append", required=True, help="where both sites dial in, e.g. tcp/0.0.0.0:7447"
    )
    relay.add_argument("--zenoh-config", help="a Zenoh JSON5 file for the relay's router")
    relay.add_argument(
        "--link", choices=LINKS, help="the links the sites dial (default: the endpoint's scheme; quic needs --secure)"
    )
    relay.add_argument(
        "--secure",
        metavar="DIR",
        help="TLS with the relay identity of `farside certs DIR`, mutual authentication, only the two sites admitted",
    )
    relay.add_argument(
        "--insecure",
        action="store_true",
        help="allow a plain --listen endpoint beyond loopback (no TLS, no access control)",
    )
    certs = sub.add_parser(
        "certs", help="make a certificate authority, site and monitor certificates and Zenoh TLS configs"
    )
    certs.add_argument("dir", help="directory to write them to")
    certs.add_argument(
        "--host",
        action="append",
        default=[],
        help="a name or address the local site uses to reach the remote site (repeatable)",
    )
    certs.add_argument(
        "--console-host",
        action="append",
        default=[],
        help="a name or address browsers use to reach the operator console over HTTPS (repeatable)",
    )
    certs.add_argument("--robot", default="youbot", help="robot name in the access-control keys")
    certs.add_argument("--force", action="store_true", help="replace certificates already in DIR")
    sub.add_parser(
        "bench",
        help="both sites over each link profile: latency, fps, round trip, exactly-once, safe stop",
        add_help=False,
    )
    demo.add_argument("--depth-noise", choices=("on", "off"), default="on", help="the cameras' depth noise model")
    demo.add_argument(
        "--sensor",
        action="append",
        default=[],
        metavar="CAMERA=MODEL",
        help="a camera's depth-sensor model, e.g. main=kinect_v1 (remote_site/depth_sensors.py); repeatable",
    )
    demo.add_argument(
        "--factory-calibration",
        action="store_true",
        help="the cameras publish intrinsics off by a factory calibration's error, not the render's truth",
    )
    operator_cli.add_parsers(sub, default_connect=local_endpoint(DEFAULT_LOCAL_LISTEN))
    return parser


def sensor_overrides(sensors: list[str], *, factory_calibration: bool) -> tuple[str, ...]:
    """``--sensor CAMERA=MODEL`` and ``--factory-calibration`` as remote-site overrides; a
    ValueError says what is wrong, before anything starts."""
    from remote_site.depth_sensors import SENSOR_NAMES  # the remote site's own list: only the demo needs it

    out = []
    for item in sensors:
        camera, sep, model = item.partition("=")
        if not sep or not camera or not model:
            raise ValueError(f"--sensor wants CAMERA=MODEL, got {item!r}")
        if model not in SENSOR_NAMES:
            raise ValueError(f"--sensor {item!r}: the model must be one of {', '.join(SENSOR_NAMES)}")
        out.append(f"camera_{camera}.sensor={model}")
    if factory_calibration:
        out += [f"camera_{camera}.factory_calibration=true" for camera in ("main", "overhead")]
    return tuple(out)


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command == "bench":  # the benchmark is a local-site program with flags of its own
        # In place of this process (same pid): a signal to `farside bench` reaches it, and no parent is left to die.
        module = (
            "local_site.soak" if any(a == "--soak" or a.startswith("--soak=") for a in rest) else "local_site.bench"
        )
        os.execv(sys.executable, [sys.executable, "-m", module, *rest])
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    setup_logging(args.log_level)
    try:
        if args.command in ("remote", "local"):
            return run_site(args.command, args)
        if args.command == "relay":
            from common.relay import RelayConfig, run_relay

            if not args.secure:
                check_clear_listen("relay", tuple(args.listen), insecure=args.insecure)
            config = RelayConfig(
                listen=tuple(args.listen),
                link=args.link,
                zenoh_config=Path(args.zenoh_config) if args.zenoh_config else None,
                secure=Path(args.secure) if args.secure else None,
            )
            return run_relay(config, stop_on_signals())
        if args.command == "graph":
            from common.graph import render

            print(render(args.format), end="")
            return 0
        if args.command == "config":
            for path in export_config(Path(args.dir), force=args.force):
                print(path)
            return 0
        if args.command == "certs":
            for path in make_secure_dir(
                Path(args.dir),
                keys=Keys(args.robot),
                hosts=tuple(args.host),
                console_hosts=tuple(args.console_host),
                force=args.force,
            ):
                print(path)
            return 0
        impairment = impairment_for(args) if args.command == "demo" else None
        rerun = demo_rerun_spec(args.rerun, args.rerun_id) if args.command == "demo" else None
        if args.command in ("register", "teach", "status"):
            rerun = parse_rerun(args.rerun, args.rerun_id)
        secure = CertDir(Path(args.secure)) if getattr(args, "secure", None) else None
    except (ValueError, FileExistsError, SettingsRefused) as exc:  # a bad site file, flag or profile: say what
        print(f"farside {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if args.command in ("register", "teach", "status"):
        return operator_cli.run(args, rerun)
    from common.demo import drive_overrides, pick_place_overrides, run_demo  # only the demo needs it

    overrides = ("camera_main.depth_noise=false",) if args.depth_noise == "off" else ()
    try:
        overrides += sensor_overrides(args.sensor, factory_calibration=args.factory_calibration)
    except ValueError as exc:
        print(f"farside demo: error: {exc}", file=sys.stderr)
        return 2
    settings = None
    if args.scenario == "pick-place":
        overrides += pick_place_overrides(
            clutter=args.clutter, objects=args.objects, seed=args.seed, disturb=tuple(args.disturb)
        )
        settings = {"clutter": args.clutter, "objects": args.objects, "disturb": list(args.disturb)}
    if args.scenario == "drive":
        overrides += drive_overrides(clutter=args.clutter, seed=args.seed)
        settings = {"clutter": args.clutter}
    return run_demo(
        duration_s=args.duration,
        seed=args.seed,
        report_path=args.report,
        log_level=args.log_level,
        scenario=args.scenario,
        remote_overrides=overrides,
        scenario_settings=settings,
        impairment=impairment,
        secure=secure,
        link=args.link,
        rerun=rerun,
    )


if __name__ == "__main__":
    sys.exit(main())
