"""``lunarsim navigate DATASET -o DIR``: closed-loop navigation on a rendered dataset
(:mod:`lunarsim.nav.navigate`)."""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

from lunarsim.errors import InputError

log = logging.getLogger(__name__)

SENSORS = ("crater", "relative", "star_tracker", "altimeter")
#: Files a navigate folder holds (a rerun replaces them; any other file refuses the folder).
OUTPUTS = frozenset({"series.csv", "frames.csv", "updates.csv", "trajectory_pf.tum", "summary.json", "errors.png",
                     "errors.pdf", "nees.png", "nees.pdf"})


def _suite(text: str) -> dict[str, bool]:
    names = [s.strip() for s in text.split(",") if s.strip()]
    bad = [s for s in names if s not in SENSORS]
    if bad or not names and text.strip():
        raise InputError(f"--sensors = {text!r}: unknown {', '.join(bad)}; expected a comma-separated subset of "
                         f"{', '.join(SENSORS)} (the IMU always runs), or '' for IMU only")
    return {s: s in names for s in SENSORS}


def _check_out(out: Path, dataset: Path) -> None:
    if out.exists() and not out.is_dir():
        raise InputError(f"-o {out}: exists and is not a folder")
    if out.resolve() == dataset.resolve():
        raise InputError(f"-o {out}: is the dataset itself; give a new folder for the results")
    if out.is_dir():
        foreign = sorted(p.name for p in out.iterdir() if p.name not in OUTPUTS)
        if foreign:
            raise InputError(f"-o {out}: holds {', '.join(foreign[:5])}{' ...' if len(foreign) > 5 else ''}, "
                             "which lunarsim navigate did not write: give a new or a previous navigate folder")


def _navigate(args: argparse.Namespace) -> int:
    from .evaluate import nav_config
    from .navigate import navigate_dataset, write_navigation

    dataset, out = Path(args.dataset), Path(args.output)
    if not (dataset / "manifest.json").is_file():
        raise InputError(f"DATASET = {str(dataset)!r}: no manifest.json there; expected a lunarsim dataset folder")
    _check_out(out, dataset)
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames = {args.max_frames}: expected an integer >= 1")
    cfg = nav_config(dataset, args.config, args.sets)
    result = navigate_dataset(dataset, config=cfg, latency_s=args.latency_s, max_frames=args.max_frames,
                              **_suite(args.sensors))
    write_navigation(result, out, plots=not args.no_plots)
    s = result["summary"]
    keys = ("final_position_error_m", "final_velocity_error_m_s", "final_attitude_error_deg", "rmse_position_m",
            "rmse_velocity_m_s", "nees_inside_fraction", "median_detect_ms", "median_match_ms", "median_track_ms",
            "median_filter_ms")
    print(json.dumps({k: s[k] for k in keys if k in s}, indent=2))
    print(f"wrote {out}")
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser(
        "navigate",
        help="closed-loop navigation on a dataset: detection, matching and tracking feed the EKF",
        description="Run the baseline crater detector, the matcher (from the filter's own prediction), the KLT "
                    "tracker and the error-state EKF (IMU, star tracker, altimeter from the dataset tables) frame "
                    "by frame; write the error series against the dataset's truth, NEES, the filter's update log, "
                    "the estimated trajectory (TUM: t x y z qx qy qz qw, planet-fixed, pf_from_body) and figures.",
    )
    p.add_argument("dataset", metavar="DATASET")
    p.add_argument("-o", "--output", required=True, metavar="DIR")
    p.add_argument("--config", help="scenario YAML whose nav section to use (default: the dataset's)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="nav.PATH=VALUE",
                   help="override a nav field, e.g. nav.filter.crater_mode=loose (repeatable)")
    p.add_argument("--sensors", default=",".join(SENSORS),
                   help=f"comma-separated suite among {', '.join(SENSORS)} (default: all; the IMU always runs)")
    p.add_argument("--latency-s", type=float, default=0.0, help="image-processing latency [s] (default 0)")
    p.add_argument("--max-frames", type=int, default=None)
    p.add_argument("--no-plots", action="store_true")
    p.set_defaults(func=_navigate)
