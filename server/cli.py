"""``lunarsim serve SCENARIO``: the PANGU-protocol server."""

from __future__ import annotations

import argparse


def _serve(args: argparse.Namespace) -> int:
    import logging

    from lunarsim.config import load_scenario
    from lunarsim.errors import InputError

    from .server import serve

    if not 0 <= args.port <= 65535:
        raise InputError(f"--port = {args.port!r}: expected a TCP port in [0, 65535]")
    scn = load_scenario(args.config, args.sets)
    log = logging.getLogger("lunarsim.server")
    if not args.quiet and log.getEffectiveLevel() > logging.INFO:
        log.setLevel(logging.INFO)  # one line per request (peer, message, reply, seconds)
    serve(scn, host=args.host, port=args.port, image_format=args.image_format)
    return 0


def add_parsers(sub) -> None:
    from lunarsim.cli import add_scenario_arguments

    from .service import IMAGE_FORMATS

    p = sub.add_parser("serve", help="serve a scenario to PANGU clients (PANGU network protocol over TCP)")
    add_scenario_arguments(p)
    p.add_argument("--host", default="127.0.0.1", help="address to bind (default loopback only)")
    p.add_argument("--port", type=int, default=10363, help="TCP port (default 10363, PANGU's)")
    p.add_argument("--image-format", choices=IMAGE_FORMATS, default="pgm",
                   help="image replies: pgm (P5, sensor bit depth), ppm (P6 8-bit), raw (8-bit grey bytes)")
    p.add_argument("-q", "--quiet", action="store_true", help="do not log each request")
    p.set_defaults(func=_serve)
