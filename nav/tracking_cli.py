"""``lunarsim track DATASET -o DIR``: run the baseline feature tracker on a dataset (or load
external tracks) and score the tracks against the dataset's own geometry
(:mod:`lunarsim.nav.tracking`)."""

from __future__ import annotations

import argparse
from collections.abc import Iterable
from pathlib import Path

from lunarsim.errors import ConfigError, InputError


def tracker_config(dataset: str | Path, sets: Iterable[str] = ()):
    """The tracker parameters: the dataset scenario's ``nav.tracker`` section, with
    ``tracker.FIELD=VALUE`` (or ``nav.tracker.FIELD=VALUE``) overrides, VALUE parsed as YAML."""
    from pydantic import ValidationError

    from lunarsim.config import parse_yaml

    from .tracking import TrackerConfig

    base: dict = {}
    if Path(dataset, "manifest.json").is_file():
        import lunarsim.datasets as lds

        nav = getattr(lds.open(dataset).scenario, "nav", None)
        section = getattr(nav, "tracker", None)
        if isinstance(section, TrackerConfig):
            base = section.model_dump()
    tree = dict(base)
    for item in sets:
        path, eq, raw = item.partition("=")
        path = path.strip().removeprefix("nav.")
        if not eq or not path.startswith("tracker.") or "." in path[len("tracker."):] or path == "tracker.":
            raise InputError(f"--set {item!r}: expected tracker.FIELD=VALUE, e.g. tracker.max_features=500; "
                             f"fields: {', '.join(TrackerConfig.model_fields)}")
        try:
            tree[path[len("tracker."):]] = parse_yaml(raw) if raw.strip() else None
        except Exception:  # noqa: BLE001 - an unparsable value is kept as text and validated
            tree[path[len("tracker."):]] = raw
    try:
        return TrackerConfig.model_validate(tree)
    except ValidationError as e:
        raise ConfigError(_format(e)) from None


def _format(err) -> str:
    """One line per problem: ``--set tracker.FIELD = VALUE: what is allowed``."""
    from .tracking import TrackerConfig

    lines = []
    for e in err.errors(include_url=False):
        name = ".".join(["tracker", *(str(k) for k in e["loc"])]) if e["loc"] else "tracker"
        if e["type"] == "extra_forbidden":
            lines.append(f"--set {name}: unknown field; expected one of {', '.join(TrackerConfig.model_fields)}")
        else:
            lines.append(f"--set {name} = {e['input']!r}: {e['msg'].removeprefix('Value error, ')}")
    return "\n".join(lines)


def _track(args: argparse.Namespace) -> int:
    from .tracking import summary_table, track_dataset, write_tracking_results

    if args.max_frames is not None and args.max_frames < 2:
        raise InputError(f"--max-frames = {args.max_frames!r}: expected at least 2 frames")
    if args.tracks is not None and args.sets:
        raise InputError("--set tracker.*: only for the baseline tracker; drop it when scoring --tracks")
    if args.tracks is not None and args.predict:
        raise InputError("--predict: only for the baseline tracker; drop it when scoring --tracks")
    cfg = None if args.tracks is not None else tracker_config(args.dataset, args.sets)
    result = track_dataset(args.dataset, config=cfg, tracks=args.tracks, max_frames=args.max_frames,
                           predict=args.predict)
    paths = write_tracking_results(result, args.output, write_tracks=args.tracks is None)
    print(f"{args.dataset}: tracker {result['tracker']}{' (truth prediction)' if args.predict else ''}")
    print(summary_table(result["summary"]))
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("track", help="track features on a dataset (baseline KLT) or score external tracks",
                       description="Run the baseline KLT feature tracker (Shi-Tomasi features, pyramidal "
                       "Kanade-Lucas, adaptive templates, outlier rejection) on a dataset, or read external "
                       "tracks, and score them against the dataset's range layer and true poses. Writes "
                       "tracks.csv (baseline only), track_scores.csv (per frame) and summary.json.")
    p.add_argument("dataset", metavar="DATASET", help="dataset directory (lunarsim generate / demo) with range layers")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="results directory")
    p.add_argument("--tracks", metavar="TRACKS.csv", default=None,
                   help="score these tracks (columns frame,t_s,track_id,u_px,v_px) instead of running the baseline")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="tracker.FIELD=VALUE",
                   help="override a tracker parameter, e.g. --set tracker.max_features=500 (repeatable)")
    p.add_argument("--max-frames", type=int, default=None, metavar="N", help="use the first N frames only")
    p.add_argument("--predict", action="store_true",
                   help="give the tracker the motion predicted from the true poses and a terrain plane "
                   "(epipolar search-space reduction)")
    p.set_defaults(func=_track)
