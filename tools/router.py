"""teledemo router: a Zenoh router for networks without multicast (there is no zenohd on
PyPI; a Python session in router mode is one).

Peer mode with multicast scouting (the default `zenoh: {}`) needs no router: use it on one
host or a LAN that passes multicast. Where multicast is blocked (many Wi-Fi and office
networks, VPNs, cloud), run `teledemo router` on one machine and give every process
`mode: client` (or `peer`) with `connect/endpoints` naming it; `listen` makes it reachable.
"""

from __future__ import annotations

import argparse
import signal
import sys
import threading

from teledemo.common.bus import BusConfigError, zenoh_config


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        metavar="ENDPOINT",
        help="Zenoh endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable; default that)",
    )
    parser.add_argument(
        "--multicast", action="store_true", help="also answer multicast scouting (off by default)"
    )
    parser.add_argument(
        "--users",
        metavar="FILE",
        help="user:password lines; only sessions with one of them may connect "
        "(Zenoh usrpwd authentication; the first line is the router's own)",
    )


def run(args: argparse.Namespace) -> int:
    import zenoh

    endpoints = args.listen or ["tcp/0.0.0.0:7447"]
    section = {
        "mode": "router",
        "listen": {"endpoints": endpoints},
        "scouting": {"multicast": {"enabled": bool(args.multicast)}},
    }
    if args.users:
        try:
            first = next(line for line in open(args.users).read().splitlines() if ":" in line)
        except (OSError, StopIteration) as exc:
            print(f"error: --users {args.users}: no user:password line ({exc})", file=sys.stderr)
            return 1
        user, password = first.split(":", 1)
        section["transport"] = {
            "auth": {"usrpwd": {"user": user, "password": password, "dictionary_file": args.users}}
        }
    try:
        session = zenoh.open(zenoh_config(section))
    except (BusConfigError, zenoh.ZError) as exc:
        print(f"error: cannot start the router on {', '.join(endpoints)}: {exc}", file=sys.stderr)
        return 1
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    print(f"router: listening on {', '.join(endpoints)} (zid {session.zid()})", flush=True)
    while not stop.wait(0.5):
        pass
    session.close()
    print("router: stopped", flush=True)
    return 0
