"""Sensor subcommands: ``lunarsim sensor characterize CONFIG -o DIR``."""

from __future__ import annotations

import argparse
import logging

from lunarsim.errors import bad_value

log = logging.getLogger(__name__)


def _characterize(args: argparse.Namespace) -> int:
    from lunarsim.cli import print_json
    from lunarsim.config import load_scenario

    from . import emva
    from .sensor import Sensor

    scenario = load_scenario(args.config, args.sets)
    if args.levels < 3:
        raise bad_value("--levels", args.levels, ">= 3 (the standard asks for >= 50)")
    if args.stack < 2:
        raise bad_value("--stack", args.stack, ">= 2 (the standard asks for >= 16)")
    if args.refine < 0:
        raise bad_value("--refine", args.refine, ">= 0")
    sensor = Sensor.from_camera(scenario.camera, seed=scenario.seed)
    h, w = sensor.shape
    if args.size < 0 or 0 < args.size < 16:
        raise bad_value("--size", args.size, "0 (whole detector) or >= 16 pixels (256 pixels at least)")
    if args.size:
        sh, sw = min(args.size, h), min(args.size, w)
        r0, c0 = (h - sh) // 2, (w - sw) // 2
        sensor = sensor.window(slice(r0, r0 + sh), slice(c0, c0 + sw))
    log.info("characterising serial %d on a %s window", sensor.config.serial, sensor.shape)
    result = emva.characterize(
        sensor, n_levels=args.levels, n_refine=args.refine, stack_length=args.stack
    )
    files = emva.write_report(result, args.output, plots=not args.no_plots)
    print_json({"files": files, "results": emva._jsonable(result.summary())})
    return 0


def add_parsers(sub) -> None:
    from lunarsim.cli import add_scenario_arguments

    p = sub.add_parser("sensor", help="camera sensor tools (EMVA 1288 characterisation)")
    ssub = p.add_subparsers(dest="sensor_command", metavar="ACTION", required=True)
    c = ssub.add_parser(
        "characterize",
        help="simulate an EMVA 1288 measurement of camera.sensor and recover its parameters",
    )
    add_scenario_arguments(c)
    c.add_argument("-o", "--output", required=True, metavar="DIR", help="output directory")
    c.add_argument("--levels", type=int, default=50, help="irradiance levels (default 50)")
    c.add_argument(
        "--refine", type=int, default=20, help="extra levels around the variance peak (default 20)"
    )
    c.add_argument("--stack", type=int, default=16, help="frames per DSNU/PRNU stack (default 16)")
    c.add_argument(
        "--size",
        type=int,
        default=256,
        help="side of the central detector window measured [px] (default 256; 0 = whole)",
    )
    c.add_argument("--no-plots", action="store_true", help="write results.json only")
    c.set_defaults(func=_characterize)
