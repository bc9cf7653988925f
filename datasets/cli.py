"""Dataset subcommands: ``lunarsim generate``, ``lunarsim info``, ``lunarsim verify``."""

from __future__ import annotations

import argparse
import json
import sys


def _generate(args: argparse.Namespace) -> int:
    from lunarsim.config import load_scenario, validate
    from lunarsim.errors import ConfigError, Interrupted

    from . import manifest as mf
    from .writer import generate, parse_frames

    if args.config is None:
        if not args.resume:
            raise ConfigError("generate: CONFIG is required (it may be omitted only with --resume)")
        m = mf.read(args.output)
        scenario = validate(m["scenario"], source=f"{args.output}/{mf.MANIFEST_NAME}")
        if args.sets:
            raise ConfigError("generate --resume without CONFIG: --set is not allowed (the dataset's scenario is used)")
    else:
        scenario = load_scenario(args.config, args.sets)
    try:
        res = generate(
            scenario,
            args.output,
            producer=args.producer,
            frames=parse_frames(args.frames) if args.frames is not None else None,
            workers=args.workers,
            scheduler=args.scheduler,
            threads=args.threads,
            resume=args.resume,
            force=args.force,
            progress=False if args.quiet else None,
            fsync=not args.no_fsync,
        )
    except KeyboardInterrupt:
        raise Interrupted(
            f"interrupted; the frames finished so far are kept in {args.output}: finish with "
            f"lunarsim generate -o {args.output} --resume"
        ) from None
    kept = f", {res.reused} kept from an earlier run" if res.reused else ""
    print(f"{res.path}: {res.n_frames} frames ({res.produced} produced{kept}); complete")
    return 0


def _demo(args: argparse.Namespace) -> int:
    from .demo import run_demo

    summary = run_demo(
        args.output, sets=args.sets, workers=args.workers, force=args.force,
        progress=False if args.quiet else None,
    )  # fmt: skip
    print(f"{summary['dataset']}: {summary['frames']} frames in {summary['seconds']} s")
    print(f"{summary['contact_sheet']}: contact sheet with the crater labels")
    return 0


def _info(args: argparse.Namespace) -> int:
    from . import manifest as mf
    from .verify import listed_files

    m = mf.read(args.path)
    if m.get("status") != "complete":  # frames finished since the manifest was written
        from pathlib import Path

        from .writer import DONE_DIR

        m["n_done"] = len(list((Path(args.path) / DONE_DIR).glob("0*.json")))
    files = listed_files(m)
    size = sum(int(f.get("bytes", 0)) for f in files.values())
    sel = m.get("selection", {})
    sc = m.get("scenario", {})
    cam = sc.get("camera", {})
    info = {
        "path": str(args.path),
        "name": m.get("name"),
        "status": m.get("status"),
        "frames": m.get("n_frames"),
        "frames_done": m.get("n_done"),
        "selection": f"{sel.get('start')}:{sel.get('stop')} of {sel.get('sequence_frames')}",
        "seed": m.get("seeds", {}).get("root"),
        "producer": m.get("producer"),
        "image": f"{cam.get('width_px')}x{cam.get('height_px')} {sc.get('output', {}).get('image_format')}",
        "layers": sc.get("output", {}).get("layers"),
        "tables": sorted(m.get("tables", {})),
        "files": len(files),
        "bytes": size,
        "versions": m.get("versions"),
    }
    if args.json:
        from lunarsim.cli import print_json

        print_json(info)
        return 0
    for k, v in info.items():
        if k == "versions":
            v = ", ".join(f"{p} {ver}" for p, ver in (v or {}).items() if ver)
        elif k == "producer" and isinstance(v, dict):
            v = f"{v.get('name')} {v.get('version') or ''}".strip()
        elif k == "bytes":
            v = f"{size / 1e6:.1f} MB"
        elif isinstance(v, list):
            v = ", ".join(map(str, v))
        print(f"{k:<12} {v}")
    return 0


def _verify(args: argparse.Namespace) -> int:
    from .verify import verify

    rep = verify(args.path)
    if args.json:
        print(json.dumps(rep.to_dict(), indent=2))
    else:
        lines = rep.lines()
        for line in lines[:-1]:
            print(line)
        print(lines[-1], file=sys.stdout)
    return 0 if rep.ok else 1


def add_parsers(sub) -> None:
    from lunarsim.cli import add_scenario_arguments

    g = sub.add_parser(
        "generate",
        help="generate (or finish with --resume) a labelled dataset",
        description="Render a scenario's image sequence with its labels and sensor tables into "
        "a dataset directory. Deterministic: the same scenario gives the same bytes for any "
        "number of workers; an interrupted run finishes with --resume.",
    )
    add_scenario_arguments(g, config_required=False)
    g.add_argument("-o", "--output", required=True, metavar="DIR", help="dataset directory")
    g.add_argument("--frames", metavar="A:B", help="only frames A..B-1 of the sequence (A:, :B, K)")
    g.add_argument("--workers", type=int, metavar="N", help="parallel workers (default: the cores)")
    g.add_argument(
        "--scheduler", metavar="ADDR",
        help="Dask: 'local' starts a LocalCluster of --workers processes; tcp://host:port uses "
        "an existing cluster (workers must see DIR). Default: a local process pool",
    )
    g.add_argument("--threads", type=int, metavar="T", help="render threads per worker (default: cores / workers)")
    g.add_argument("--resume", action="store_true", help="finish an interrupted dataset in DIR")
    g.add_argument("--force", action="store_true", help="replace an existing dataset in DIR")
    g.add_argument("--producer", metavar="NAME", help="frame producer: a registered name or module:attr")
    g.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    g.add_argument("--no-fsync", action="store_true", help="do not flush files to disk (faster, less durable)")
    g.set_defaults(func=_generate)

    d = sub.add_parser(
        "demo",
        help="generate the built-in demo dataset (30 frames, 512 x 512) and a contact sheet",
        description="Generate the built-in demo scenario (a short powered-descent segment) into "
        "OUT/dataset and draw its crater labels on a contact sheet OUT/contact_sheet.png. "
        "Re-running resumes or reuses a finished dataset; --force starts over.",
    )
    d.add_argument("-o", "--output", default="demo-output", metavar="OUT", help="output folder (default: demo-output)")
    d.add_argument("--workers", type=int, metavar="N", help="parallel workers (default: the cores)")
    d.add_argument("--force", action="store_true", help="replace an existing demo dataset")
    d.add_argument("-q", "--quiet", action="store_true", help="no progress bar")
    d.add_argument("--set", dest="sets", action="append", default=[], metavar="PATH=VALUE",
                   help="override a field of the demo scenario (repeatable)")
    d.set_defaults(func=_demo)

    i = sub.add_parser("info", help="summarise a dataset directory")
    i.add_argument("path", metavar="DIR")
    i.add_argument("--json", action="store_true", help="machine-readable output")
    i.set_defaults(func=_info)

    v = sub.add_parser(
        "verify",
        help="re-hash every file of a dataset; exit 0 clean, 1 problems, 2 not a dataset",
    )
    v.add_argument("path", metavar="DIR")
    v.add_argument("--json", action="store_true", help="machine-readable output")
    v.set_defaults(func=_verify)
