"""teledemo tune: change the mapper's scales live, without a restart.

    teledemo tune pos_scale=0.1 rot_scale=0.5

publishes a MapperParams message on mapper/params; the running mapper applies it, logs it
and answers on mapper/active_params with every value now in force, which this prints.
The logger records both, so each change is in the episode it happened in.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import sys
import time

from teledemo.common.bus import PubMaster, SubMaster
from teledemo.common.config import load_launch
from teledemo.common.node import open_bus
from teledemo.common.subcommands import add_rig_arguments
from teledemo.schemas import MapperParams, topics
from teledemo.schemas.codec import ENVELOPE_FIELDS

TUNABLE = [f.name for f in dataclasses.fields(MapperParams) if f.name not in ENVELOPE_FIELDS]


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("values", nargs="+", metavar="NAME=VALUE", help=", ".join(TUNABLE))
    add_rig_arguments(parser)
    parser.add_argument("--timeout", type=float, default=5.0, help="seconds to wait for the mapper")


def run(args: argparse.Namespace) -> int:
    params = MapperParams()
    for item in args.values:
        name, _, raw = item.partition("=")
        if name not in TUNABLE:
            print(
                f"error: {name!r} is not tunable (tunable: {', '.join(TUNABLE)})", file=sys.stderr
            )
            return 2
        try:
            value = float(raw)
        except ValueError:
            print(f"error: {item}: {raw!r} is not a number", file=sys.stderr)
            return 2
        if not (math.isfinite(value) and value > 0):
            print(f"error: {item}: must be a positive number", file=sys.stderr)
            return 2
        setattr(params, name, value)
    bus = open_bus("tune", load_launch(args.config, args.set))
    try:
        sm = SubMaster(bus, [], queued=[topics.MAPPER_ACTIVE_PARAMS])
        pm = PubMaster(bus)
        deadline = time.monotonic() + args.timeout
        sent_at = 0.0
        while time.monotonic() < deadline:
            if time.monotonic() - sent_at > 1.0:  # until the mapper answers
                pm.send(topics.MAPPER_PARAMS, dataclasses.replace(params))
                sent_at = time.monotonic()
            sm.update(timeout=0.1)
            for _t, _r, msg in sm.drain():
                wanted = {n: getattr(params, n) for n in TUNABLE if getattr(params, n) is not None}
                if isinstance(msg, MapperParams) and all(
                    getattr(msg, n) == v for n, v in wanted.items()
                ):
                    print(" ".join(f"{n}={getattr(msg, n):g}" for n in TUNABLE))
                    return 0
        print(
            f"error: no mapper answered on {bus.key(topics.MAPPER_ACTIVE_PARAMS)}", file=sys.stderr
        )
        return 1
    finally:
        bus.close()
