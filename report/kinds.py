"""Recognise a result folder by its files and turn it into a report :class:`Section`.

Known kinds (tried in this order, see :data:`KINDS`):

- ``dataset``: ``manifest.json`` of ``lunarsim generate`` (format ``lunarsim-dataset``);
- ``sweep``: ``sweep.json`` + ``results.csv`` of ``lunarsim sweep``;
- ``score``: ``summary.json`` (with ``detector`` and ``summary``) + ``frames.csv`` of
  ``lunarsim score``;
- ``terrain``: ``terrain_stats.json`` or ``patch.json`` of ``lunarsim terrain [--plots]``;
- ``sensor``: ``results.json`` of ``lunarsim sensor characterize`` (EMVA 1288);
- ``results``: any other folder with figures (PNG/SVG/JPEG) or tables (CSV), e.g. Monte Carlo,
  navigation or tracking results: its ``*.json`` summaries, CSV tables and figures are shown
  as they are, so new result kinds appear without code changes.
"""

from __future__ import annotations

import json
import logging
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError

from . import figures as figs
from .model import FIGURE_TYPES, Figure, Section, Table
from .sources import Sources, flatten, fmt_cell, relative

log = logging.getLogger(__name__)

#: What ``lunarsim report`` accepts (shown in its error messages).
ACCEPTED = ("a dataset (manifest.json), a sweep (sweep.json + results.csv), a score folder "
            "(summary.json + frames.csv), a terrain folder (terrain_stats.json / patch.json), a sensor "
            "characterisation (results.json), or any folder with figures (*.png, *.svg, *.jpg) or tables "
            "(*.csv)")

#: Captions of the figures the lunarsim commands write, by file stem.
CAPTIONS: dict[str, str] = {
    "shaded": "Shaded relief of the terrain patch",
    "hillshade": "Hillshade of the DEM",
    "sfd": "Crater size-frequency distribution (catalog vs production function)",
    "sfd_cumulative": "Cumulative crater size-frequency distribution",
    "r_plot": "Relative (R-plot) crater size-frequency distribution",
    "depth_to_diameter": "Crater depth-to-diameter ratio (d/D) measured on the DEM",
    "slopes": "Slope distribution (roughness)",
    "deviogram": "Deviogram: RMS height difference vs baseline (roughness, Hurst exponent)",
    "crater_profile": "Radial profile of a crater",
    "view": "Perspective view of the terrain patch",
    "photon_transfer": "Photon transfer curve (EMVA 1288)",
    "snr": "Signal-to-noise ratio vs irradiance (EMVA 1288)",
    "a_detection_matching": "Detection and matching rate vs the swept value",
    "b_false_rates": "False detection and false match rate vs the swept value",
    "c_crater_accuracy": "Crater centre and radius accuracy vs the swept value",
    "d_position_fix": "Position-fix error vs the swept value",
    "e_execution_time": "Execution time vs the swept value",
    "f_tracking": "Feature-tracking error and track survival vs the swept value",
    "contact_sheet": "Example frames at chosen sweep values (true positives, false alarms, misses)",
    "rates_vs_size": "Detection rates vs crater size",
}

#: Folders inside a result folder that are not searched for figures (frames, per-row files).
SKIP_DIRS = frozenset({"datasets", "points", "frames", "labels", "layers", "tables", "done"})

#: Mean lunar radius [m], the altitude reference when a dataset's poses give no positions.
MOON_RADIUS_M = 1_737_400.0

#: Frames shown on a dataset's contact sheet.
CONTACT_FRAMES = 6


def caption_for(path: Path) -> str:
    """The caption of a figure file: a known one, else its name in words."""
    known = CAPTIONS.get(path.stem)
    if known:
        return known
    words = path.stem.replace("_", " ").replace("-", " ").strip()
    return words[:1].upper() + words[1:]


def figure_files(folder: Path, *, depth: int = 1) -> list[Path]:
    """Figure files in ``folder`` and its sub-folders down to ``depth`` (sorted, one per stem:
    PNG before SVG before JPEG; PDF copies of figures are skipped)."""
    found: dict[tuple[Path, str], Path] = {}
    rank = {s: i for i, s in enumerate(FIGURE_TYPES)}
    for p in _files(folder, depth):
        if p.suffix.lower() not in FIGURE_TYPES or p.name.startswith("."):
            continue
        key = (p.parent, p.stem)
        if key not in found or rank[p.suffix.lower()] < rank[found[key].suffix.lower()]:
            found[key] = p
    order = {stem: i for i, stem in enumerate(CAPTIONS)}
    return sorted(found.values(), key=lambda p: (len(p.relative_to(folder).parts), order.get(p.stem, len(order)), str(p)))


def _files(folder: Path, depth: int) -> list[Path]:
    out = []
    for p in sorted(folder.iterdir()):
        if p.name.startswith("."):
            continue
        if p.is_file():
            out.append(p)
        elif p.is_dir() and depth > 0 and p.name not in SKIP_DIRS and not (p / "manifest.json").is_file():
            out += _files(p, depth - 1)
    return out


def read_figures(src: Sources, folder: Path, *, depth: int = 1, skip: tuple[str, ...] = ()) -> list[Figure]:
    """Every figure file of a folder as a :class:`Figure` with its caption."""
    out = []
    for p in figure_files(folder, depth=depth):
        if p.name in skip:
            continue
        rel = relative(p, folder)
        out.append(Figure(f"{caption_for(p)} ({rel})", src.read_bytes(p), FIGURE_TYPES[p.suffix.lower()], rel))
    return out


def kv_table(title: str, pairs: list[tuple[str, str]], source: str | None = None) -> Table:
    """A two-column key / value table."""
    return Table(title, ["key", "value"], [[k, v] for k, v in pairs], total_rows=len(pairs), source=source)


def _sort_versions(v: Any) -> dict[str, str]:
    return {str(k): str(x) for k, x in sorted(v.items())} if isinstance(v, dict) else {}


# ----------------------------------------------------------------------------- dataset


def _json_keys(path: Path) -> dict:
    try:
        doc = json.loads(path.read_text())
    except (OSError, ValueError):
        return {}
    return doc if isinstance(doc, dict) else {}


def is_dataset(folder: Path) -> bool:
    """A ``lunarsim generate`` manifest (other studies, e.g. Monte Carlo, write a manifest with
    their own ``kind``)."""
    if not (folder / "manifest.json").is_file():
        return False
    m = _json_keys(folder / "manifest.json")
    return "format" in m or ("kind" not in m and ("producer" in m or "frames" in m))


def dataset_section(src: Sources, folder: Path) -> Section:
    """A ``lunarsim generate`` dataset: the ``lunarsim info`` summary, example frames, the
    trajectory and the navigation-sensor tables."""
    m = src.read_json(folder / "manifest.json")
    if not isinstance(m, dict) or m.get("format") not in (None, "lunarsim-dataset"):
        raise InputError(f"{folder / 'manifest.json'}: format = {m.get('format') if isinstance(m, dict) else m!r}: "
                         "expected a lunarsim dataset manifest (format 'lunarsim-dataset')")
    sc = m.get("scenario") or {}
    sec = Section("dataset", f"Dataset {m.get('name') or folder.name}", folder, scenario=sc or None,
                  versions=_sort_versions(m.get("versions")), seeds=_seeds(m.get("seeds")), figures_first=True)
    sec.facts = _dataset_facts(m, folder)
    cam = sc.get("camera") or {}
    if cam:
        sec.tables.append(kv_table("Camera", [(k, v) for k, v in flatten(cam) if not k.startswith("sensor.") and v][:40]))
    traj = sc.get("trajectory") or {}
    if traj:
        sec.tables.append(kv_table("Trajectory", flatten(traj, limit=40)))
    frames = [f for f in m.get("frames") or [] if isinstance(f, dict) and f.get("status", "done") == "done"]
    sheet = _contact_sheet(src, folder, frames)
    if sheet:
        sec.figures.append(sheet)
    tables = m.get("tables") or {}
    poses = _table_file(folder, tables.get("poses"))
    if poses is not None:
        fig = _trajectory_figure(src, folder, poses, _table_file(folder, tables.get("truth")))
        if fig:
            sec.figures.append(fig)
        sec.tables.append(src.csv_table(poses, folder, title="Poses (tables/poses.csv)", max_rows=10))
    sensors = [(name, p) for name in ("imu", "star_tracker", "altimeter")
               if (p := _table_file(folder, tables.get(name))) is not None]
    if sensors:
        _sensor_tables(src, folder, sensors, sec)
    sec.figures += read_figures(src, folder, depth=0)  # e.g. the demo's contact sheet
    return sec


def _seeds(seeds: Any) -> dict[str, Any]:
    if not isinstance(seeds, dict):
        return {} if seeds is None else {"root": seeds}
    return {k: v for k, v in seeds.items() if k in ("root", "stages") or not isinstance(v, (dict, list))}


def _dataset_facts(m: dict[str, Any], folder: Path) -> list[tuple[str, str]]:
    sel = m.get("selection") or {}
    sc = m.get("scenario") or {}
    cam = sc.get("camera") or {}
    out = sc.get("output") or {}
    files = dict(m.get("files") or {})
    for f in m.get("frames") or []:
        if isinstance(f, dict):
            files.update(f.get("files") or {})
    size = sum(int(f.get("bytes", 0)) for f in files.values() if isinstance(f, dict))
    prod = m.get("producer")
    prod = f"{prod.get('name')} {prod.get('version') or ''}".strip() if isinstance(prod, dict) else prod
    facts = {
        "path": str(folder),
        "name": m.get("name"),
        "status": m.get("status"),
        "frames": m.get("n_frames"),
        "frames_done": m.get("n_done"),
        "selection": f"{sel.get('start')}:{sel.get('stop')} of {sel.get('sequence_frames')}",
        "seed": (m.get("seeds") or {}).get("root") if isinstance(m.get("seeds"), dict) else m.get("seeds"),
        "producer": prod,
        "image": f"{cam.get('width_px')}x{cam.get('height_px')} {out.get('image_format')}",
        "layers": ", ".join(map(str, out.get("layers") or [])),
        "tables": ", ".join(sorted(m.get("tables") or {})),
        "files": len(files),
        "size": f"{size / 1e6:.1f} MB",
    }
    return [(k, fmt_cell(v)) for k, v in facts.items()]


def _table_file(folder: Path, spec: Any) -> Path | None:
    if not isinstance(spec, dict) or not isinstance(spec.get("file"), str):
        return None
    p = folder / spec["file"]
    return p if p.suffix == ".csv" and p.is_file() else None


def _contact_sheet(src: Sources, folder: Path, frames: list[dict[str, Any]]) -> Figure | None:
    picks = sorted({round(i) for i in np.linspace(0, len(frames) - 1, min(CONTACT_FRAMES, len(frames)))}) \
        if frames else []
    shown = []
    for i in picks:
        f = frames[i]
        names = list(f.get("files") or {})
        image = next((n for n in names if n.startswith("frames/")), None)
        if image is None or not (folder / image).is_file():
            continue
        label = next((n for n in names if n.startswith("labels/") and n.endswith(".csv")), None)
        rows = src.read_csv(folder / label)[1] if label and (folder / label).is_file() else None
        shown.append((f"frame {f.get('index', i)}", src.read_image(folder / image), rows))
    if not shown:
        return None
    return Figure(f"Example frames: {len(shown)} of {len(frames)}, evenly spaced, crater labels drawn",
                  figs.contact_sheet(shown))


def _column(rows: list[dict[str, str]], name: str) -> np.ndarray | None:
    if not rows or name not in rows[0]:
        return None
    return np.array([float(r[name]) if r[name] not in ("", None) else np.nan for r in rows])


def _trajectory_figure(src: Sources, folder: Path, poses: Path, truth: Path | None) -> Figure | None:
    _, rows = src.read_csv(poses)
    t, alt = _column(rows, "t_s"), _column(rows, "altitude_m")
    if t is None or alt is None:
        return None
    xyz = _xyz(rows, "position_mid_pf_m")
    line_t, line_alt, line_xyz = t, alt, xyz
    if truth is not None:
        _, trows = src.read_csv(truth)
        tt, txyz = _column(trows, "t"), _xyz(trows, "position_pf_m")
        if tt is not None and txyz is not None:
            # the mean radius the altitudes are measured from, from the poses where they have positions
            radius = float(np.nanmedian(np.linalg.norm(xyz, axis=0) - alt)) if xyz is not None else MOON_RADIUS_M
            line_t, line_xyz = tt, txyz
            line_alt = np.linalg.norm(txyz, axis=0) - radius
    lat = lon = None
    if line_xyz is not None:
        lat, lon = figs.lat_lon_deg(*line_xyz)
    png = figs.trajectory(line_t, line_alt, lat_deg=lat, lon_deg=lon, frames_t_s=t, frames_alt_m=alt)
    what = "altitude vs time and ground track" if lat is not None else "altitude vs time"
    used = "tables/poses.csv" + (", tables/truth.csv" if line_t is not t else "")
    return Figure(f"Trajectory: {what} ({used})", png)


def _xyz(rows: list[dict[str, str]], prefix: str) -> np.ndarray | None:
    """(3, N) the columns ``<prefix>_x/_y/_z``, or None when one is missing."""
    cols = [_column(rows, f"{prefix}_{c}") for c in "xyz"]
    return None if any(c is None for c in cols) else np.vstack(cols)


def _sensor_tables(src: Sources, folder: Path, tables: list[tuple[str, Path]], sec: Section) -> None:
    summary, series = [], []
    for name, p in tables:
        cols, rows = src.read_csv(p)
        t = _column(rows, "t")
        span = f"{t[0]:.3f} .. {t[-1]:.3f}" if t is not None and len(t) else ""
        rate = f"{(len(t) - 1) / (t[-1] - t[0]):.4g}" if t is not None and len(t) > 1 and t[-1] > t[0] else ""
        summary.append([name, relative(p, folder), str(len(rows)), span, rate, ", ".join(cols)])
        plot = [c for c in cols if c not in ("t", "index", "frame", "valid")][:3]
        data = {c: v for c in plot if (v := _column(rows, c)) is not None}
        if t is not None and len(t) and data:
            series.append((name, t, data))
    sec.tables.append(Table("Navigation sensors", ["table", "file", "rows", "t [s]", "rate [Hz]", "columns"],
                            summary, total_rows=len(summary)))
    if series:
        sec.figures.append(Figure("Navigation-sensor measurements vs time (first columns of each table)",
                                  figs.sensor_series(series)))


# ----------------------------------------------------------------------------- sweep


def is_sweep(folder: Path) -> bool:
    return (folder / "sweep.json").is_file() and (folder / "results.csv").is_file()


def sweep_section(src: Sources, folder: Path) -> Section:
    """A ``lunarsim sweep`` results folder: the sweep, its pooled points, the per-frame results
    (first rows) and its figures."""
    doc = src.read_json(folder / "sweep.json")
    doc = doc if isinstance(doc, dict) else {}
    sw = doc.get("sweep") or {}
    sec = Section("sweep", f"Sweep {sw.get('name') or folder.name}", folder, scenario=doc.get("base_tree") or None)
    params = sw.get("parameters") or {}
    sec.facts = [("path", str(folder)), ("name", fmt_cell(sw.get("name"))), ("design", fmt_cell(sw.get("design"))),
                 ("parameters", ", ".join(params) if isinstance(params, dict) else fmt_cell(params)),
                 ("points", str(len(doc.get("points") or []))),
                 ("frames per point", fmt_cell(sw.get("frames_per_point"))),
                 ("detector", fmt_cell(doc.get("detector") or sw.get("detector"))),
                 ("sweep sha256", fmt_cell(doc.get("sha256")))]
    if "seed" in sw:
        sec.seeds = {"sweep": sw["seed"]}
    sec.tables.append(kv_table("Sweep definition (sweep.json)", flatten(sw, limit=60), "sweep.json"))
    if (folder / "points.csv").is_file():
        sec.tables.append(src.csv_table(folder / "points.csv", folder, title="Pooled results per point (points.csv)",
                                        max_rows=200))
    sec.tables.append(src.csv_table(folder / "results.csv", folder, title="Per-frame results (results.csv)"))
    sec.figures = read_figures(src, folder)
    ds = sorted((folder / "datasets").glob("*/manifest.json")) if (folder / "datasets").is_dir() else []
    if ds:
        m = src.read_json(ds[0])
        if isinstance(m, dict):
            sec.versions = _sort_versions(m.get("versions"))
        sec.notes.append(f"{len(ds)} frame datasets in datasets/ (versions from {relative(ds[0], folder)})")
    return sec


# ----------------------------------------------------------------------------- score


def is_score(folder: Path) -> bool:
    """``lunarsim score`` output: its summary names the detector (``lunarsim navigate`` also
    writes summary.json + frames.csv, read by the generic reader)."""
    return ((folder / "summary.json").is_file() and (folder / "frames.csv").is_file()
            and "detector" in _json_keys(folder / "summary.json"))


def score_section(src: Sources, folder: Path) -> Section:
    """A ``lunarsim score`` results folder: metrics per setting, identification, frames, plots."""
    doc = src.read_json(folder / "summary.json")
    doc = doc if isinstance(doc, dict) else {}
    sec = Section("score", f"Scores {folder.name} ({doc.get('detector') or 'detector ?'})", folder)
    sec.facts = [("path", str(folder)), ("dataset", fmt_cell(doc.get("dataset"))),
                 ("detector", fmt_cell(doc.get("detector")))]
    summ = doc.get("summary")
    if isinstance(summ, dict) and summ and all(isinstance(v, dict) for v in summ.values()):
        sec.tables.append(matrix_table("Detection scores per setting (summary.json)", summ, "summary.json"))
    for key, title in (("identification", "Identification and position fixes"), ("matching", "Matching"),
                       ("thresholds", "Thresholds"), ("rules", "Scoring rules")):
        if isinstance(doc.get(key), dict):
            t = kv_table(f"{title} (summary.json: {key})", flatten(doc[key], limit=60), "summary.json")
            sec.tables.append(t if key != "identification" else Table(t.title, t.columns, t.rows, t.total_rows,
                                                                       t.source, collapsible=False))
    for name in ("frames.csv", "identification.csv"):
        if (folder / name).is_file():
            sec.tables.append(src.csv_table(folder / name, folder))
    sec.figures = read_figures(src, folder)
    return sec


def matrix_table(title: str, doc: dict[str, dict[str, Any]], source: str | None = None) -> Table:
    """A dict of dicts of scalars as a metric x column table (one column per outer key)."""
    cols = list(doc)
    keys: list[str] = []
    for v in doc.values():
        keys += [k for k, x in v.items() if k not in keys and not isinstance(x, (dict, list))]
    rows = [[k] + [fmt_cell(doc[c].get(k, "")) for c in cols] for k in keys]
    return Table(title, ["metric", *cols], rows, total_rows=len(rows), source=source, collapsible=False)


# ----------------------------------------------------------------------------- terrain


def is_terrain(folder: Path) -> bool:
    return (folder / "terrain_stats.json").is_file() or (
        (folder / "patch.json").is_file() and (folder / "shaded.png").is_file())


def terrain_section(src: Sources, folder: Path) -> Section:
    """A ``lunarsim terrain [--plots]`` folder: the patch, its measured statistics (SFD, d/D,
    slopes, Hurst exponent) and the figures."""
    sec = Section("terrain", f"Terrain {folder.name}", folder, figures_first=True)
    sec.facts = [("path", str(folder))]
    if (folder / "patch.json").is_file():
        patch = src.read_json(folder / "patch.json")
        if isinstance(patch, dict):
            sec.facts += [(k, fmt_cell(patch[k])) for k in ("shape", "resolution_m", "lod", "seed") if k in patch]
            if "seed" in patch:
                sec.seeds = {"root": patch["seed"]}
    if (folder / "terrain_stats.json").is_file():
        stats = src.read_json(folder / "terrain_stats.json")
        if isinstance(stats, dict):
            stats = {k: v for k, v in stats.items() if k != "files"}
            sec.tables.append(kv_table("Terrain statistics (terrain_stats.json)", flatten(stats), "terrain_stats.json"))
    if (folder / "catalog.csv").is_file():
        sec.tables.append(src.csv_table(folder / "catalog.csv", folder, title="Crater catalog (catalog.csv)",
                                        max_rows=10))
    sec.figures = read_figures(src, folder)
    return sec


# ----------------------------------------------------------------------------- sensor


def is_sensor(folder: Path) -> bool:
    p = folder / "results.json"
    if not p.is_file():
        return False
    try:
        head = p.read_bytes()[:400].decode("utf-8", errors="replace")
    except OSError:
        return False
    return "EMVA" in head


def sensor_section(src: Sources, folder: Path) -> Section:
    """A ``lunarsim sensor characterize`` folder: EMVA 1288 results and their curves."""
    doc = src.read_json(folder / "results.json")
    sec = Section("sensor", f"Sensor characterisation {folder.name}", folder, figures_first=True)
    sec.facts = [("path", str(folder))]
    if isinstance(doc, dict):
        sec.facts.append(("standard", fmt_cell(doc.get("standard"))))
        sec.tables.append(kv_table("EMVA 1288 results (results.json)",
                                   [kv for kv in flatten(doc) if kv[0] != "standard"], "results.json"))
    sec.figures = read_figures(src, folder)
    return sec


# ----------------------------------------------------------------------------- generic


def generic_section(src: Sources, folder: Path) -> Section:
    """Any result folder: its JSON summaries (flattened), CSV tables and figures."""
    sec = Section("results", f"Results {folder.name}", folder)
    sec.facts = [("path", str(folder))]
    for p in sorted(folder.glob("*.json")):
        if p.name.startswith("."):
            continue
        doc = src.read_json(p)
        if isinstance(doc, dict):
            _provenance_from(doc, sec)
            doc = {k: v for k, v in doc.items() if k not in ("scenario", "versions")}
        sec.tables.append(kv_table(f"{p.name}", flatten(doc), p.name))
    for p in sorted(folder.glob("*.csv")):
        if not p.name.startswith("."):
            sec.tables.append(src.csv_table(p, folder))
    sec.figures = read_figures(src, folder)
    if not sec.figures and not any(t.source and t.source.endswith(".csv") for t in sec.tables):
        raise InputError(f"{folder}: not a result folder lunarsim report knows (no figures or CSV tables); "
                         f"expected {ACCEPTED}")
    return sec


def _provenance_from(doc: dict[str, Any], sec: Section) -> None:
    if isinstance(doc.get("scenario"), dict) and sec.scenario is None:
        sec.scenario = doc["scenario"]
    if isinstance(doc.get("versions"), dict):
        sec.versions.update(_sort_versions(doc["versions"]))
    for key in ("seed", "seeds"):
        if key in doc and not sec.seeds:
            sec.seeds = _seeds(doc[key])


#: (name, test, section builder), tried in order; the generic reader comes last.
KINDS: tuple[tuple[str, Callable[[Path], bool], Callable[[Sources, Path], Section]], ...] = (
    ("dataset", is_dataset, dataset_section),
    ("sweep", is_sweep, sweep_section),
    ("score", is_score, score_section),
    ("terrain", is_terrain, terrain_section),
    ("sensor", is_sensor, sensor_section),
    ("results", lambda folder: True, generic_section),
)


def recognise(folder: Path) -> str:
    """The kind of a result folder (``results`` for the generic reader)."""
    return next(name for name, test, _ in KINDS if test(folder))


def read_section(src: Sources, folder: str | Path) -> Section:
    """Recognise ``folder`` and read it into a :class:`Section`.

    Raises
    ------
    InputError
        The folder does not exist, is not a folder, or holds nothing a report can show.
    """
    folder = Path(folder).absolute()
    if not folder.exists():
        raise InputError(f"DIR = {str(folder)!r}: no such folder; expected {ACCEPTED}")
    if not folder.is_dir():
        raise InputError(f"DIR = {str(folder)!r}: not a folder; expected {ACCEPTED}")
    kind = recognise(folder)
    builder = next(b for name, _, b in KINDS if name == kind)
    log.info("%s: %s", folder, kind)
    return builder(src, folder)
