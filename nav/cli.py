"""``lunarsim detect IMAGE`` (baseline detector on one image), ``lunarsim score DATASET`` and
``lunarsim sweep SWEEP.yaml`` (parameter sweeps, :mod:`lunarsim.nav.sweep`)."""

from __future__ import annotations

import argparse
import logging
import math
from pathlib import Path

import numpy as np

from lunarsim.errors import InputError, OutputError

log = logging.getLogger(__name__)


def read_image(path: str | Path) -> np.ndarray:
    """Read an 8/16-bit (or float) PNG / TIFF as a 2-D array (colour averaged to gray)."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"IMAGE = {str(path)!r}: file not found")
    try:
        if path.suffix.lower() in (".tif", ".tiff"):
            import tifffile

            img = tifffile.imread(path)
        else:
            import skimage.io

            img = skimage.io.imread(path)
    except Exception as e:  # noqa: BLE001 - any decoder failure is bad input
        raise InputError(f"IMAGE = {str(path)!r}: cannot read as PNG/TIFF: {e}") from None
    img = np.asarray(img)
    if img.ndim == 3 and img.shape[-1] in (3, 4):
        img = img[..., :3].astype(np.float32).mean(axis=-1)
    if img.ndim != 2:
        raise InputError(f"IMAGE = {str(path)!r}: shape {img.shape}: expected a gray (H, W) or RGB image")
    return img


def overlay(image: np.ndarray, dets, *, color=(255, 40, 40)) -> np.ndarray:
    """(H, W, 3) uint8: the image stretched to 8 bits with the detected ellipses drawn."""
    from skimage.draw import ellipse_perimeter

    img = image.astype(np.float64)
    lo, hi = np.percentile(img, (0.5, 99.5))
    g = np.clip((img - lo) / max(hi - lo, 1e-12) * 255.0, 0, 255).astype(np.uint8)
    rgb = np.repeat(g[..., None], 3, axis=2)
    h, w = g.shape
    for u, v, a, b, ang in zip(dets.u_px, dets.v_px, dets.a_px, dets.b_px, dets.angle_rad, strict=True):
        # skimage: orientation is the angle of the major (row-)axis measured from the row axis
        rr, cc = ellipse_perimeter(int(round(v)), int(round(u)), int(round(a)), int(round(b)),
                                   orientation=math.pi / 2 - ang, shape=(h, w))
        rgb[rr, cc] = color
    return rgb


def _detect(args: argparse.Namespace) -> int:
    from .config import NavConfig
    from .detections import DetectionMeta
    from .detector import BaselineDetector

    cfg = NavConfig()
    if args.config:
        from lunarsim.config import load_scenario

        cfg = load_scenario(args.config, args.sets).nav
    img = read_image(args.image)
    meta = None
    if args.sun_azimuth_deg is not None:
        if not math.isfinite(args.sun_azimuth_deg):
            raise InputError(f"--sun-azimuth-deg = {args.sun_azimuth_deg!r}: expected a finite angle")
        meta = DetectionMeta.from_sun_azimuth(math.radians(args.sun_azimuth_deg))
    det = BaselineDetector(cfg.detector)
    dets = det.detect(img, meta)
    stem = Path(args.image).with_suffix("")
    out_png = Path(args.output) if args.output else stem.with_name(stem.name + "_craters.png")
    out_json = Path(args.json) if args.json else out_png.with_suffix(".json")
    try:
        import skimage.io

        skimage.io.imsave(out_png, overlay(img, dets), check_contrast=False)
    except OSError as e:
        raise OutputError(f"-o {out_png}: cannot write overlay: {e}") from None
    dets.to_json(out_json, frame=Path(args.image).stem)
    d = det.last
    az = math.degrees(math.atan2(d.sun_dir_px[1], d.sun_dir_px[0]))
    print(f"{args.image}: {len(dets)} craters ({d.n_shade} shaded, {d.n_lit} lit objects), "
          f"sun azimuth in image {az:.1f} deg ({'estimated' if d.sun_estimated else 'given'}), "
          f"{1e3 * d.time_s:.0f} ms")
    print(f"wrote {out_png} and {out_json}")
    return 0


def _score(args: argparse.Namespace) -> int:
    from .evaluate import nav_config, score_dataset, summary_table, write_results

    cfg = nav_config(args.dataset, args.config, args.sets)
    if args.max_frames is not None and args.max_frames < 1:
        raise InputError(f"--max-frames = {args.max_frames!r}: expected a positive number of frames")
    match = args.match or args.pose_error_m is not None or args.attitude_error_deg is not None
    result = score_dataset(args.dataset, detector=args.detector, config=cfg, max_frames=args.max_frames,
                           match=match, pose_error_m=args.pose_error_m, attitude_error_deg=args.attitude_error_deg)
    paths = write_results(result, args.output, plots=not args.no_plots)
    print(f"{args.dataset}: detector {args.detector}")
    print(summary_table(result))
    print("wrote " + ", ".join(str(p) for p in paths))
    return 0


def _sweep(args: argparse.Namespace) -> int:
    from lunarsim.errors import Interrupted

    from .sweep import run_sweep

    try:
        res = run_sweep(args.sweep, args.output, sets=args.sets, workers=args.workers, max_points=args.max_points,
                        force=args.force, figures=not args.no_figures, frames_only=args.frames_only,
                        scheduler=args.scheduler)
    except KeyboardInterrupt:
        raise Interrupted(f"interrupted; the rows scored so far are kept in {args.output}: run the same command "
                          "again to finish the sweep") from None
    kept = res.n_rows - res.scored
    print(f"{res.path}: {res.n_points} points, {res.n_rows} rows (frames x detectors; {res.scored} scored now"
          f"{f', {kept} kept from an earlier run' if kept else ''}) in {res.seconds:.1f} s")
    print("wrote " + ", ".join(str(p) for p in res.files))
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("detect", help="detect craters in one image (baseline detector), write an overlay")
    p.add_argument("image", metavar="IMAGE", help="8/16-bit PNG or TIFF (gray or RGB)")
    p.add_argument("-o", "--output", metavar="OUT.png", help="overlay PNG (default IMAGE_craters.png)")
    p.add_argument("--json", metavar="OUT.json", help="detections JSON (default: next to the overlay)")
    p.add_argument("--sun-azimuth-deg", type=float, default=None, metavar="DEG",
                   help="direction towards the Sun in the image, from +u (right) towards +v (down); "
                   "estimated when omitted")
    p.add_argument("--config", metavar="CONFIG", default=None,
                   help="scenario YAML whose nav.detector section sets the parameters")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="PATH=VALUE",
                   help="override a scenario field, e.g. --set nav.detector.tile_px=96")
    p.set_defaults(func=_detect)

    q = sub.add_parser("score", help="score crater detections on a dataset (tables, summary, plots)")
    q.add_argument("dataset", metavar="DATASET", help="dataset directory (lunarsim generate)")
    q.add_argument("--detector", default="baseline", metavar="baseline|PATH",
                   help="'baseline' (run the baseline detector) or a directory of per-frame detection "
                   "files NNNNNN.json / NNNNNN.csv (schema: lunarsim.nav.detections)")
    q.add_argument("-o", "--output", required=True, metavar="RESULTS", help="results directory")
    q.add_argument("--config", metavar="CONFIG", default=None,
                   help="scenario YAML whose nav section replaces the dataset's (thresholds, detector)")
    q.add_argument("--set", dest="sets", action="append", default=[], metavar="nav.PATH=VALUE",
                   help="override a nav field of the dataset's scenario (or of --config), e.g. "
                   "--set nav.strict.centre_t=0.4 or nav.detector.method=pairs (repeatable)")
    q.add_argument("--max-frames", type=int, default=None, metavar="N", help="score the first N frames only")
    q.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    q.add_argument("--match", action="store_true",
                   help="also match the detections to the dataset's catalog from a perturbed true pose and "
                   "score identifications and position fixes (implied by the two options below)")
    q.add_argument("--pose-error-m", type=float, default=None, metavar="M",
                   help="position error of the predicted pose [m] (default nav.matching.pose_error_m, 100)")
    q.add_argument("--attitude-error-deg", type=float, default=None, metavar="DEG",
                   help="attitude error of the predicted pose [deg] (default nav.matching.attitude_error_deg, 1)")
    q.set_defaults(func=_score)

    w = sub.add_parser("sweep", help="run (or resume) a parameter sweep: generate frames per point, score them, "
                       "tables and figures",
                       description="Generate frames over a grid or Latin hypercube of scenario values given in "
                       "SWEEP.yaml (see lunarsim.nav.sweep and configs/sweeps/), score each with the nav "
                       "package, write results.csv / results.parquet and figures into DIR. Re-running the "
                       "same command resumes; a folder of another sweep is refused.")
    w.add_argument("sweep", metavar="SWEEP.yaml", help="sweep file")
    w.add_argument("-o", "--output", required=True, metavar="DIR", help="results directory")
    w.add_argument("--set", dest="sets", action="append", default=[], metavar="PATH=VALUE",
                   help="override a field of the sweep file, e.g. --set frames_per_point=2 (repeatable)")
    w.add_argument("--workers", type=int, default=1, metavar="N", help="processes generating and scoring datasets "
                   "in parallel (default 1)")
    w.add_argument("--scheduler", metavar="ADDR", help="Dask: 'local' starts a LocalCluster of --workers processes; "
                   "tcp://host:port uses an existing cluster (workers must see DIR). Default: a local process pool")
    w.add_argument("--max-points", type=int, default=None, metavar="N", help="run only the first N points now")
    w.add_argument("--force", action="store_true", help="replace the results of another sweep in DIR (or remove "
                   "the rows of detectors, or of a tracker, that this run drops or defines differently)")
    w.add_argument("--no-figures", action="store_true", help="tables only")
    w.add_argument("--frames-only", action="store_true", help="generate the frames and DIR/frames.csv only (to run "
                   "your own detector or tracker on them, then `detector: FOLDER` / `tracker: FOLDER` in the sweep file), "
                   "score nothing")
    w.set_defaults(func=_sweep)
