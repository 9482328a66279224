"""The ``farside`` command: run the remote site, the local site, or both with a check."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import sys
import threading
from pathlib import Path

from common import operator_cli
from common.heartbeat import publish_heartbeats
from common.keys import Keys
from common.processes import free_port
from common.service_main import setup_logging
from common.signals import stop_on_signals
from common.impairment.profile import ImpairmentProfile, parse_profile
from common.impairment.proxy import ImpairmentProxy, parse_hostport
from common.supervisor import DEPLOY_DIR, SiteSpec, Supervisor, load_site, with_overrides
from common.zenoh_session import ZenohConfig, open_session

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
    if site == "local" and not connect:
        raise ValueError("farside local needs --connect ENDPOINT (the remote site's router)")
    if not listen:
        raise ValueError(f"farside {site} needs a --listen endpoint for its services")
    profile = impairment_for(args)
    with contextlib.ExitStack() as stack:
        services_endpoint = local_endpoint(listen[0])
        if profile is not None and site == "local":
            proxy = stack.enter_context(ImpairmentProxy(listen=("127.0.0.1", 0), upstream=parse_hostport(connect[0]), profile=profile))
            connect = (proxy.endpoint,)
            log.info("local site: link to %s impaired by %s", args.connect[0] if args.connect else spec.connect[0], profile.describe())
        elif profile is not None:
            private = f"tcp/127.0.0.1:{free_port()}"
            proxy = stack.enter_context(ImpairmentProxy(listen=parse_hostport(listen[0]), upstream=parse_hostport(private), profile=profile))
            listen, services_endpoint = (private,), private
            log.info("remote site: link impaired by %s in front of %s", profile.describe(), proxy.endpoint)
        return _serve_site(site, args, spec, listen, connect, services_endpoint)


def _serve_site(site: str, args: argparse.Namespace, spec: SiteSpec, listen: tuple[str, ...],
                connect: tuple[str, ...], services_endpoint: str) -> int:
    zconf = ZenohConfig(
        mode="router",
        listen=listen,
        connect=connect,
        config_file=Path(args.zenoh_config) if args.zenoh_config else spec.zenoh_config,
    )
    stop = stop_on_signals()
    with open_session(zconf) as session:
        log.info("%s site: router listening on %s%s", site, ", ".join(listen),
                 f", connected to {', '.join(connect)}" if connect else "")
        beats = None
        if site == "local":  # the operator's presence, watched by the robot side
            beats = threading.Thread(target=publish_heartbeats, args=(session, Keys(spec.robot), stop), daemon=True)
            beats.start()
        Supervisor(spec, router_endpoint=services_endpoint, seed=args.seed, log_level=args.log_level).run(stop)
        if beats is not None:
            beats.join(timeout=1.0)
    return 0


def _site_flags(p: argparse.ArgumentParser, *, listen_help: str) -> None:
    p.add_argument("--listen", action="append", help=listen_help)
    p.add_argument("--config", help="site file (default deploy/<site>_site.toml)")
    p.add_argument("--zenoh-config", help="Zenoh JSON5 file for this site's router (overrides the site file)")
    p.add_argument("--seed", type=int, default=0, help="seed for everything random (depth noise)")
    _impair_flag(p)
    p.add_argument("--set", action="append", default=[], metavar="SERVICE.KEY=VALUE",
                   help="override one service setting, VALUE in JSON (e.g. camera_main.fps=15)")


def _impair_flag(p: argparse.ArgumentParser) -> None:
    p.add_argument("--impair", metavar="PROFILE",
                   help="impair the link between the sites: a name from deploy/impairment_profiles.toml "
                        "(lan, wifi, lte, satellite, lossy, congested, ...) or e.g. latency=120ms,jitter=30ms,loss=5%%,rate=20mbit; "
                        "per direction: to_remote:latency=50ms;to_local:rate=5mbit")


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="farside", description="Teleoperate a robot across a network.")
    parser.add_argument("--log-level", default="info")
    sub = parser.add_subparsers(dest="command", required=True)

    remote = sub.add_parser("remote", help="run the remote site (robot, simulator, cameras)")
    _site_flags(remote, listen_help=f"router endpoint to listen on (default from the site file, {DEFAULT_REMOTE_LISTEN})")

    local = sub.add_parser("local", help="run the local site (operator side)")
    local.add_argument("--connect", action="append", help="the remote site's router endpoint, e.g. tcp/10.0.0.2:7447")
    _site_flags(local, listen_help=f"endpoint for this site's services (default {DEFAULT_LOCAL_LISTEN})")

    demo = sub.add_parser("demo", help="both sites on this machine, then a scripted check and a report")
    demo.add_argument("--duration", type=float, help="seconds to run (default: until Ctrl-C)")
    demo.add_argument("--seed", type=int, default=0)
    demo.add_argument("--report", help="write the JSON report here")
    demo.add_argument("--scenario", default="check", choices=("check", "weld-path"),
                      help="what the simulated operator does (default: the foundation check)")
    _impair_flag(demo)
    sub.add_parser("bench", help="both sites over each link profile: latency, fps, round trip, exactly-once, safe stop",
                   add_help=False)
    demo.add_argument("--depth-noise", choices=("on", "off"), default="on", help="the cameras' depth noise model")
    operator_cli.add_parsers(sub, default_connect=local_endpoint(DEFAULT_LOCAL_LISTEN))
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args, rest = parser.parse_known_args(argv)
    if args.command == "bench":  # the benchmark is a local-site program with flags of its own
        import subprocess

        return subprocess.call([sys.executable, "-m", "local_site.bench", *rest])
    if rest:
        parser.error(f"unrecognized arguments: {' '.join(rest)}")
    setup_logging(args.log_level)
    try:
        if args.command in ("remote", "local"):
            return run_site(args.command, args)
        impairment = impairment_for(args) if args.command == "demo" else None
    except ValueError as exc:  # a bad site file, flag or profile: say what, no traceback
        print(f"farside {args.command}: error: {exc}", file=sys.stderr)
        return 2
    if args.command in ("register", "teach"):
        return operator_cli.run(args)
    from common.demo import run_demo  # only the demo needs it

    return run_demo(duration_s=args.duration, seed=args.seed, report_path=args.report, log_level=args.log_level,
                    scenario=args.scenario, remote_overrides=("camera_main.depth_noise=false",) if args.depth_noise == "off" else (),
                    impairment=impairment)


if __name__ == "__main__":
    sys.exit(main())
