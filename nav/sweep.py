"""Parameter sweeps: generate frames over a grid or Latin hypercube of scenario values, score them.

A sweep file (YAML) names a base scenario, the parameters (any scenario field by its dotted
path, as ``--set`` takes it) with their values or ranges, the design, the number of frames per
point and what to score::

    base: ../demo.yaml            # relative to the sweep file
    set: [camera.width_px=128]    # fixed overrides applied to every point
    parameters:
      illumination.sun_elevation_deg: {range: [2, 90], count: 12}
      trajectory.motion.altitude_km: {values: [50, 15, 10]}
    design: grid                  # grid: every combination; lhs: Latin hypercube of `points`
    frames_per_point: 20
    start_s: [700, 760]           # image time drawn uniformly per frame (the altitude band)
    score: [detection, matching]  # detection always; matching / fix: match from a perturbed pose;
                                  # tracking: track an image sequence (track_images)
    detector: baseline            # or a folder of detection files per frame (your detector), or a list
    seed: 1

What is randomised per frame
----------------------------
Frame k of a point is its own one-image dataset: the scenario's root ``seed`` (terrain,
sensor noise, render samples) and, when ``start_s`` is given, the image time (hence the
position and altitude along the trajectory) are drawn from
``rng_for(sweep seed, "sweep.frame", k)`` - the same for every point (common random numbers:
differences between points come from the swept value, not from other terrain) - or from
``(point, k)`` with ``common_random_numbers: false``. Attitude follows the trajectory's
attitude law at that time.

Datasets that share a seed and image time (frame k of every point, with common random
numbers) run one after another in one worker (a *bundle*, frame-major): the producer's
:class:`~lunarsim.datasets.cache.TerrainCache` then builds frame k's world, patch, mesh and
Mitsuba scene once and, in a sun-elevation sweep, only re-lights them for each point (same
bytes as building each dataset alone; ``benchmarks/bench_sweep.py`` measures the gain).

Datasets are keyed by the scenario without its ``nav`` section, so parameters under ``nav.``
(e.g. the position-knowledge error ``nav.matching.pose_error_m``) reuse the same frames and
only re-score them.

Several detectors
-----------------
``detector`` may be a list: ``baseline``, folders of detection files (as below; the string is
the detector's name, or ``{name: mine, folder: FOLDER}``) and named baseline variants
``{name: strict, set: [nav.detector.template_threshold=5]}`` (``nav.*`` overrides of every
frame's nav section, validated against the scenario schema when the sweep is loaded). The
frames are generated once and scored once per detector: each row has a ``detector`` column
and its own file (the baseline's ``points/NNNN/frame_KKKK.json``, another detector's
``points/NNNN/det-<name>-<hash>/frame_KKKK.json``), a rerun scores only the (point, frame,
detector) rows missing, ``points.csv`` pools per (point, detector) and the figures draw one
curve per detector. The detectors are not part of the sweep's hash: adding one to a finished
folder scores only it; a folder holding rows of a detector that the sweep drops or defines
differently (another folder or set) is refused unless ``--force``, which removes those rows.

Tracking
--------
With ``tracking`` in ``score`` each frame's dataset holds ``track_images`` (>= 2) images from
the frame's image time at the scenario's ``trajectory.images.frame_rate_hz`` (its key then
differs from a one-image frame's; a sweep without tracking keeps its keys and hash).
Detection and matching are scored on the first image; the baseline
:class:`~lunarsim.nav.tracking.KltTracker` (the frame's ``nav.tracker``) runs over the sequence
and is scored against the range layer and true poses (:func:`~lunarsim.nav.tracking.track_dataset`):
``track_*`` columns (tracks, alive after n < track_images frames, median length, RMS / median /
p95 error [px], fraction of scored tracks ever off by > 1 px, ms per frame). ``points.csv``
pools the RMS over the scored observations and the fraction over the scored tracks (and gives
medians of the rest); ``figures/f_tracking`` draws them. Your own tracker: ``tracker:
<folder>`` with ``<folder>/<dataset key>/tracks.csv`` (:data:`~lunarsim.nav.tracking.TRACK_COLUMNS`,
frames 0 .. track_images - 1 of the dataset; ``frames.csv`` names each sequence and its
tracks file); rows scored with one tracker are not resumed with another without ``--force``.

SNR
---
Every row has ``snr`` and ``signal_e``: the frame's mean signal electrons over the terrain
(from its noise-free radiance layer through the sensor model at the recorded exposure) over
the EMVA 1288 temporal noise (:mod:`lunarsim.nav.snr`); ``points.csv`` has their median.
``x: snr`` draws the figures against each point's median SNR instead of a parameter.

Your own detector
-----------------
``lunarsim sweep SWEEP.yaml -o DIR --frames-only`` generates every frame and lists them in
``DIR/frames.csv`` (point, frame, dataset key, image path). Run the detector on those images,
write ``<folder>/<dataset key>/000000.json`` (:mod:`lunarsim.nav.detections` schema; CSV also
accepted), set ``detector: <folder>`` in the sweep file (or ``--set detector=<folder>``) and
run the sweep again into ``DIR``: the frames are reused and scored with those detections.
(A folder whose rows were scored with another detector is refused without ``--force``.)

Output folder
-------------
``sweep.json`` (the resolved sweep, its points and hash, the detectors and tracker),
``datasets/<key>/`` (the frames, ``lunarsim generate`` datasets), ``points/NNNN/[det-.../]frame_KKKK.json``
(one scored row each, written atomically), ``frames.csv`` (where each frame's image is),
``results.csv`` / ``results.parquet`` (one row per point, frame and detector), ``points.csv``
(pooled per point and detector). A rerun skips every row already scored (resume); a folder
of another sweep is refused.
"""

from __future__ import annotations

import csv
import hashlib
import io
import itertools
import json
import logging
import math
import os
import re
import shutil
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from lunarsim.errors import ConfigError, InputError, OutputError

log = logging.getLogger(__name__)

SWEEP_FILE = "sweep.json"
SWEEP_VERSION = 1

#: Scenario fields a sweep sets itself (per frame); they cannot be swept.
RESERVED = ("seed", "trajectory.images.count")


class ParameterSpec(BaseModel):
    """Values of one swept parameter: a list, or a range [lo, hi] (grid: ``count`` values)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    values: list[Any] | None = Field(None, min_length=1)
    range: tuple[float, float] | None = None
    count: int | None = Field(None, ge=1, le=10_000)

    @model_validator(mode="after")
    def _one(self):
        if (self.values is None) == (self.range is None):
            raise ValueError("give exactly one of values: [...] or range: [lo, hi]")
        if self.range is not None:
            lo, hi = self.range
            if not (math.isfinite(lo) and math.isfinite(hi) and lo <= hi):
                raise ValueError(f"range = {list(self.range)!r}: expected finite [lo, hi] with lo <= hi")
        if self.values is not None and self.count is not None:
            raise ValueError("count goes with range, not with values")
        return self

    def grid(self) -> list[Any]:
        if self.values is not None:
            return list(self.values)
        if self.count is None:
            raise ValueError("a range needs count in a grid design")
        lo, hi = self.range
        return [float(v) for v in np.linspace(lo, hi, self.count)] if self.count > 1 else [float(lo)]


class DetectorSpec(BaseModel):
    """One detector of a sweep: the baseline, a named baseline variant (``set``: ``nav.*``
    overrides, e.g. ``nav.detector.template_threshold=4``) or a folder of detection files."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(min_length=1, max_length=200)
    set: list[str] = Field(default_factory=list)
    """``nav.PATH=VALUE`` overrides of every frame's nav section (baseline variants)."""
    folder: str | None = None
    """Folder of detection files (relative to the sweep file); see the module docstring."""

    @model_validator(mode="after")
    def _check(self):
        if self.folder is not None and self.set:
            raise ValueError(f"detector {self.name!r}: give folder (detection files) or set (a baseline variant), "
                             "not both")
        for item in self.set:
            path = item.split("=", 1)[0].strip()
            if "=" not in item or not path.startswith("nav."):
                raise ValueError(f"detector {self.name!r}: set entry {item!r}: expected nav.PATH=VALUE, e.g. "
                                 "nav.detector.template_threshold=4 (a variant changes only the nav section)")
        if self.name == "baseline" and (self.set or self.folder is not None):
            raise ValueError("detector name 'baseline' is the plain baseline; give a variant or folder another name")
        return self

    @property
    def kind(self) -> str:
        return "folder" if self.folder is not None else "variant" if self.set else "baseline"


class SweepConfig(BaseModel):
    """A validated sweep file (module docstring)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "sweep"
    base: str
    """Base scenario YAML, relative to the sweep file."""
    set: list[str] = Field(default_factory=list)
    """Fixed ``PATH=VALUE`` overrides of every point (applied before the swept values)."""
    parameters: dict[str, ParameterSpec] = Field(min_length=1)
    design: Literal["grid", "lhs"] = "grid"
    points: int | None = Field(None, ge=1, le=100_000)
    """lhs: number of points (one per stratum of every parameter)."""
    frames_per_point: int = Field(1, ge=1, le=10_000)
    start_s: tuple[float, float] | None = None
    """Image time drawn uniformly in [lo, hi] per frame [s]; None: the base scenario's."""
    common_random_numbers: bool = True
    score: list[Literal["detection", "matching", "fix", "tracking"]] = Field(default_factory=lambda: ["detection"])
    track_images: int = Field(4, ge=2, le=1000)
    """With ``tracking`` scored: images per frame's dataset (a sequence at the scenario's
    ``trajectory.images.frame_rate_hz`` from the frame's image time); unused otherwise."""
    tracker: str = "baseline"
    """``baseline`` (:class:`~lunarsim.nav.tracking.KltTracker` with the frame's ``nav.tracker``)
    or a folder (relative to the sweep file) of ``<dataset key>/tracks.csv`` files."""
    detector: str | list[str | DetectorSpec] = "baseline"
    """``baseline``, a folder (relative to the sweep file) of detection files per dataset:
    ``<folder>/<dataset key>/000000.json`` (or ``.csv``; schema :mod:`lunarsim.nav.detections`)
    for the frame listed in ``frames.csv`` (``lunarsim sweep --frames-only`` writes it), or a
    list of such entries and ``{name: ..., set: [nav.PATH=VALUE, ...]}`` baseline variants
    (``{name: ..., folder: ...}`` names a folder); every detector scores the same frames."""
    seed: int = Field(0, ge=0, le=2**63 - 1)
    x: str | None = None
    """Parameter on the figures' x axis (default: the first); the others give one curve each."""
    contact_points: list[int] | None = None
    """Point indices shown on the contact sheet (default: first, middle, last)."""
    producer: str | None = None
    """Frame producer of lunarsim generate (default: the renderer)."""

    @model_validator(mode="after")
    def _check(self):
        if self.design == "lhs":
            if self.points is None:
                raise ValueError("design lhs needs points: N")
            for k, p in self.parameters.items():
                if p.count is not None:
                    raise ValueError(f"parameters.{k}.count: lhs draws `points` values; give no count")
        elif self.points is not None:
            raise ValueError("points goes with design lhs (a grid has every combination)")
        else:
            for k, p in self.parameters.items():
                if p.range is not None and p.count is None:
                    raise ValueError(f"parameters.{k}: a range needs count in a grid design")
        if self.start_s is not None and not (0 <= self.start_s[0] <= self.start_s[1]):
            raise ValueError(f"start_s = {list(self.start_s)!r}: expected [lo, hi] with 0 <= lo <= hi")
        for k in self.parameters:
            if k in RESERVED or (k == "trajectory.images.start_s" and self.start_s is not None):
                raise ValueError(f"parameters.{k}: set by the sweep per frame; it cannot be swept")
        if self.x is not None and self.x not in self.parameters and self.x != "snr":
            raise ValueError(f"x = {self.x!r}: expected one of the parameters {sorted(self.parameters)} or 'snr'")
        specs = self.detectors
        if not specs:
            raise ValueError("detector = []: expected 'baseline', a folder or a list of at least one detector")
        names = [d.name for d in specs]
        dup = sorted({n for n in names if names.count(n) > 1})
        if dup:
            raise ValueError(f"detector: names {dup} given more than once; expected one name per detector")
        return self

    @property
    def match(self) -> bool:
        return "matching" in self.score or "fix" in self.score

    @property
    def tracking(self) -> bool:
        return "tracking" in self.score

    @property
    def detectors(self) -> list[DetectorSpec]:
        """The detectors (the single-string form as a one-entry list)."""
        items = [self.detector] if isinstance(self.detector, str) else list(self.detector)
        return [d if isinstance(d, DetectorSpec) else DetectorSpec(name=d) if d == "baseline"
                else DetectorSpec(name=d, folder=d) for d in items]

    @property
    def x_param(self) -> str:
        return self.x or next(iter(self.parameters))


# --------------------------------------------------------------------------- loading and planning


@dataclass(frozen=True)
class Sweep:
    """A loaded sweep: its config, the base scenario tree and the planned points."""

    config: SweepConfig
    source: Path
    base_tree: dict[str, Any]
    points: list[dict[str, Any]]
    """Per point the swept values {dotted path: value}."""
    frames: list[list[dict[str, Any]]]
    """Per point and frame: ``{"seed", "start_s", "scenario"}`` (scenario: resolved JSON tree)."""

    def doc(self) -> dict[str, Any]:
        """What ``sweep.json`` holds (everything that decides the results), with its hash."""
        cfg = self.config.model_dump(mode="json")
        cfg.pop("detector")  # not in the hash: frames made with --frames-only are scored later
        cfg.pop("tracker")  # the same
        if not self.config.tracking:  # unused: a sweep without tracking keeps its hash
            cfg.pop("track_images")
        body = {"version": SWEEP_VERSION, "sweep": cfg, "base_tree": self.base_tree, "points": self.points}
        return {**body, "sha256": _sha(body), "detector": self.detector_defs(),
                "tracker": (self.tracker_dir() if self.config.tracking else None) or "baseline"}

    def detector_defs(self) -> list[dict[str, Any]]:
        """What defines each detector's rows: ``{"name", "kind", "folder" | "set"}`` (folders resolved)."""
        out = []
        for d in self.config.detectors:
            e: dict[str, Any] = {"name": d.name, "kind": d.kind}
            if d.folder is not None:
                e["folder"] = str((self.source.parent / d.folder).resolve())
            if d.set:
                e["set"] = list(d.set)
            out.append(e)
        return out

    def tracker_dir(self) -> str | None:
        """The folder of external ``tracks.csv`` files (None: the baseline tracker)."""
        if self.config.tracker == "baseline":
            return None
        return str((self.source.parent / self.config.tracker).resolve())


def _sha(obj: Any) -> str:
    return hashlib.sha256(json.dumps(obj, sort_keys=True, separators=(",", ":")).encode()).hexdigest()


def read_sweep_file(path: str | Path, sets: Iterable[str] = ()) -> tuple[SweepConfig, Path]:
    """Read and validate a sweep YAML.

    ``sets``: ``PATH=VALUE`` overrides of the sweep file (VALUE parsed as YAML), e.g.
    ``frames_per_point=2`` or ``parameters.illumination.sun_elevation_deg.count=4`` (the
    parameter's own dotted path sits between ``parameters.`` and the spec field).
    """
    from lunarsim.config import format_validation_error, load_tree, parse_yaml

    path = Path(path)
    tree = load_tree(path)
    for item in sets:
        if "=" not in item:
            raise ConfigError(f"--set {item!r}: expected PATH=VALUE, e.g. frames_per_point=5")
        k, v = item.split("=", 1)
        parts = k.strip().split(".")
        if parts[0] == "parameters" and len(parts) > 2:  # parameters.<dotted path>.<values|range|count>
            parts = ["parameters", ".".join(parts[1:-1]), parts[-1]]
        elif parts[0] == "parameters" and len(parts) == 2:
            parts = ["parameters", parts[1]]
        node = tree
        for p in parts[:-1]:
            if not isinstance(node.get(p), dict):
                node[p] = {}
            node = node[p]
        try:
            node[parts[-1]] = parse_yaml(v)
        except yaml.YAMLError as e:
            raise ConfigError(f"--set {item!r}: VALUE is not valid YAML ({getattr(e, 'problem', e)})") from None
    try:
        return SweepConfig.model_validate(tree), path
    except ValidationError as e:
        raise ConfigError(format_validation_error(e, tree, str(path), model=SweepConfig)) from None


def _lhs(cfg: SweepConfig) -> list[dict[str, Any]]:
    """Latin hypercube: per parameter, one value in each of the ``points`` equal strata."""
    from lunarsim.rng import rng_for

    n = cfg.points
    cols = {}
    for j, (k, p) in enumerate(cfg.parameters.items()):
        rng = rng_for(cfg.seed, "sweep.design", j)
        u = (rng.permutation(n) + rng.random(n)) / n
        if p.range is not None:
            lo, hi = p.range
            cols[k] = [float(lo + ui * (hi - lo)) for ui in u]
        else:
            cols[k] = [p.values[min(int(ui * len(p.values)), len(p.values) - 1)] for ui in u]
    return [{k: cols[k][i] for k in cfg.parameters} for i in range(n)]


def plan_points(cfg: SweepConfig) -> list[dict[str, Any]]:
    """The swept values of every point, in order (grid: the last parameter varies fastest)."""
    if cfg.design == "lhs":
        return _lhs(cfg)
    keys = list(cfg.parameters)
    return [dict(zip(keys, combo, strict=True)) for combo in itertools.product(*(cfg.parameters[k].grid() for k in keys))]


def _override(path: str, value: Any) -> str:
    return f"{path}={json.dumps(value)}"


def load_sweep(path: str | Path, sets: Iterable[str] = ()) -> Sweep:
    """Load a sweep file, plan its points and validate every point's scenario.

    Raises
    ------
    ConfigError
        Naming the sweep field (``parameters.<path>``) and the value: an unknown scenario
        path, a value the scenario schema refuses, an empty sweep.
    """
    from lunarsim.config import apply_overrides, load_tree, validate
    from lunarsim.rng import int_seed, rng_for

    cfg, src = read_sweep_file(path, sets)
    base = (src.parent / cfg.base)
    tree = load_tree(base)
    try:
        fixed = apply_overrides(tree, cfg.set)
        validate(fixed, source=f"{src}: base {base} with set")
    except ConfigError as e:
        raise ConfigError(f"{src}: set: {e}") from None
    points = plan_points(cfg)
    for k in cfg.parameters:  # attribute each bad value to its parameter
        vals = cfg.parameters[k].values if cfg.parameters[k].values is not None else list(cfg.parameters[k].range)
        for v in vals:
            try:
                validate(apply_overrides(fixed, [_override(k, v)]), source=f"base {base}")
            except ConfigError as e:
                msg = str(e).replace("--set ", "")
                raise ConfigError(f"{src}: parameters.{k} = {v!r}: {msg}") from None
    for j, d in enumerate(cfg.detectors):  # a variant's nav overrides, against the schema
        if d.set:
            try:
                validate(apply_overrides(fixed, d.set), source=f"base {base}")
            except ConfigError as e:
                msg = str(e).replace("--set ", "")
                raise ConfigError(f"{src}: detector[{j}] ({d.name}).set = {list(d.set)!r}: {msg}") from None
    count = cfg.track_images if cfg.tracking else 1
    frames = []
    for i, pt in enumerate(points):
        tree_i = apply_overrides(fixed, [_override(k, v) for k, v in pt.items()])
        row = []
        for f in range(cfg.frames_per_point):
            key = (f,) if cfg.common_random_numbers else (i, f)
            seed = int_seed(cfg.seed, "sweep.frame", *key)
            sets_f = [f"seed={seed}", f"trajectory.images.count={count}"]
            start = None
            if cfg.start_s is not None:
                lo, hi = cfg.start_s
                start = float(lo + rng_for(cfg.seed, "sweep.frame", *key).random() * (hi - lo))
                sets_f.append(f"trajectory.images.start_s={start!r}")
            try:
                sc = validate(apply_overrides(tree_i, sets_f), source=f"base {base}")
            except ConfigError as e:
                shown = ", ".join(f"{k} = {v!r}" for k, v in pt.items())
                raise ConfigError(f"{src}: point {i} ({shown}), frame {f}: {e}") from None
            row.append({"seed": seed, "start_s": sc.trajectory.images.start_s,
                        "scenario": sc.model_dump(mode="json")})
        frames.append(row)
    return Sweep(cfg, src, tree, points, frames)


# --------------------------------------------------------------------------- the results folder


def dataset_key(scenario_tree: dict[str, Any], producer: str | None) -> str:
    """Folder key of a frame's dataset: the scenario without ``nav`` (scoring only)."""
    return _sha({"scenario": {k: v for k, v in scenario_tree.items() if k != "nav"}, "producer": producer})[:16]


def _prepare_dir(out: Path, doc: dict[str, Any], *, force: bool) -> None:
    """Create ``out`` or check it holds this sweep; refuse anything else (OutputError)."""
    if out.exists() and not out.is_dir():
        raise OutputError(f"-o {out}: is a file, expected a results directory")
    meta = out / SWEEP_FILE
    if out.exists() and any(out.iterdir()):
        if not meta.is_file():
            raise OutputError(f"-o {out}: the directory is not empty and holds no sweep results ({SWEEP_FILE} "
                              "missing); choose a new or empty directory")
        try:
            old = json.loads(meta.read_text(encoding="utf-8"))
        except (OSError, ValueError) as e:
            raise OutputError(f"-o {out}/{SWEEP_FILE}: unreadable ({e}); choose another directory") from None
        if old.get("sha256") != doc["sha256"]:
            if not force:
                raise OutputError(f"-o {out}: holds the results of another sweep ({_first_diff(old, doc)}); "
                                  "nothing was changed: choose another directory, or --force to replace them")
            for name in ("points", "datasets", "figures"):
                shutil.rmtree(out / name, ignore_errors=True)
            for name in ("results.csv", "results.parquet", "points.csv", SWEEP_FILE):
                (out / name).unlink(missing_ok=True)
        elif old.get("detector") != doc["detector"] or old.get("tracker", "baseline") != doc["tracker"]:
            _check_scored_rows(out, old, doc, force=force)
        else:
            return
    out.mkdir(parents=True, exist_ok=True)
    _atomic_text(meta, json.dumps(doc, indent=1) + "\n")


def _check_scored_rows(out: Path, old: dict[str, Any], doc: dict[str, Any], *, force: bool) -> None:
    """The same sweep with other detectors (or tracker): keep the rows of every detector still
    defined the same way; refuse (without ``force``) when rows exist of a detector that this
    run drops or defines differently, or any rows when the tracker changed (the tables would
    lose or mix them); with ``force`` remove those rows."""
    old_det = old.get("detector")
    if old_det == "baseline":  # version-1 form of the plain baseline: the same rows
        old_det = [{"name": "baseline", "kind": "baseline"}]
    tracker_changed = old.get("tracker", "baseline") != doc["tracker"]
    if not isinstance(old_det, list) or tracker_changed:  # a version-1 folder (one detector) or another tracker
        stale = [None] if any((out / "points").glob("*/frame_*.json")) or any(
            (out / "points").glob("*/*/frame_*.json")) else []
        what = (f"tracker = {old.get('tracker', 'baseline')!r}, not {doc['tracker']!r}" if tracker_changed else
                f"detector = {old_det!r}, not {[d['name'] for d in doc['detector']]!r}")
    else:
        new = {d["name"]: d for d in doc["detector"]}
        stale = [d for d in old_det if new.get(d["name"]) != d and _has_rows(out, d["name"])]
        what = "; ".join(f"detector {d['name']!r} ({d.get('folder') or d.get('set') or d['kind']})"
                         + (" is not in this sweep's detectors" if d["name"] not in new else
                            f" defined differently now ({_det_text(new[d['name']])})") for d in stale)
    if stale and not force:
        raise OutputError(f"-o {out}: holds rows scored with {what}; nothing was changed: choose another directory, "
                          "or --force to remove those rows")
    for d in stale:
        if d is None:
            shutil.rmtree(out / "points", ignore_errors=True)
        else:
            for p in _row_files(out, d["name"]):
                p.unlink()


def _det_text(d: dict[str, Any]) -> str:
    return str(d.get("folder") or d.get("set") or d["kind"])


def _slug(name: str) -> str:
    """Folder of a (non-baseline) detector's rows: its name made file-safe, plus a short hash."""
    return "det-" + re.sub(r"[^A-Za-z0-9._-]+", "_", name)[-40:] + "-" + _sha(name)[:8]


def _row_files(out: Path, name: str) -> list[Path]:
    pattern = "*/frame_*.json" if name == "baseline" else f"*/{_slug(name)}/frame_*.json"
    return sorted((out / "points").glob(pattern))


def _has_rows(out: Path, name: str) -> bool:
    return bool(_row_files(out, name))


def _first_diff(old: dict[str, Any], new: dict[str, Any]) -> str:
    from lunarsim.datasets.manifest import tree_diff

    a = {"sweep": old.get("sweep"), "base_tree": old.get("base_tree"), "points": old.get("points")}
    b = {"sweep": new.get("sweep"), "base_tree": new.get("base_tree"), "points": new.get("points")}
    diff = tree_diff(a, b)
    return "differs in " + "; ".join(diff[:3]) if diff else "other version"


def _atomic_text(path: Path, text: str) -> None:
    _atomic_bytes(path, text.encode("utf-8"))


def _atomic_bytes(path: Path, data: bytes) -> None:
    from lunarsim.datasets.atomic import write_bytes

    write_bytes(path, data, fsync=False)


# --------------------------------------------------------------------------- one dataset, its rows


def _row_path(out: Path, point: int, frame: int, detector: str = "baseline") -> Path:
    """Row file of (point, frame) scored by ``detector``: ``points/NNNN/frame_KKKK.json`` for
    the baseline, ``points/NNNN/<detector slug>/frame_KKKK.json`` for the others."""
    d = out / "points" / f"{point:04d}"
    return (d if detector == "baseline" else d / _slug(detector)) / f"frame_{frame:04d}.json"


def _ensure_dataset(root: Path, scenario_tree: dict[str, Any], producer: str | None, threads: int | None) -> float:
    """Generate the one-frame dataset in ``root`` unless complete; returns its generation time [s]."""
    from lunarsim.config import validate
    from lunarsim.datasets import manifest as mf
    from lunarsim.datasets.writer import generate

    tfile = root.parent / f"{root.name}.time.json"
    if (root / mf.MANIFEST_NAME).is_file() and mf.read(root).get("status") == "complete" and tfile.is_file():
        return float(json.loads(tfile.read_text())["generate_s"])
    t0 = time.perf_counter()
    generate(validate(scenario_tree), root, producer=producer, workers=1, threads=threads,
             resume=(root / mf.MANIFEST_NAME).is_file(), progress=False, fsync=False)
    dt = time.perf_counter() - t0
    _atomic_text(tfile, json.dumps({"generate_s": dt}) + "\n")
    return dt


def run_group(task: dict[str, Any]) -> list[dict[str, Any]]:
    """Generate one dataset (if needed) and score every (point, frame) row that uses it, once
    per detector that has no row yet.

    ``task``: ``out``, ``key``, ``scenario`` (JSON tree), ``producer``, ``match``, ``threads``,
    ``rows`` (list of ``{"point", "frame", "values", "seed", "start_s", "nav", "detectors"}``:
    the names still to score), ``detectors`` (name -> ``{"folder": None | folder of detection
    files, "set": nav overrides}``), ``tracking`` (None, or ``{"images", "folder"}``: the
    sequence length and the folder of external tracks, None for the baseline), ``frames_only``.
    Runs in a pool worker; picklable in and out.
    """
    out = Path(task["out"])
    ds = out / "datasets" / task["key"]
    gen_s = _ensure_dataset(ds, task["scenario"], task["producer"], task.get("threads"))
    if task.get("frames_only"):
        return []
    for name, d in task["detectors"].items():
        if d["folder"] is not None and not (Path(d["folder"]) / task["key"]).is_dir():
            raise InputError(f"detector {name} = {d['folder']}: no folder {task['key']} of detection files for dataset "
                             f"{ds} (see {out / 'frames.csv'}); expected {Path(d['folder']) / task['key']}/000000.json "
                             "or .csv")
    trk = task.get("tracking")
    if trk is not None and trk["folder"] is not None and not (Path(trk["folder"]) / task["key"] / "tracks.csv").is_file():
        raise InputError(f"tracker = {trk['folder']}: no tracks file for dataset {ds} (see {out / 'frames.csv'}); "
                         f"expected {Path(trk['folder']) / task['key'] / 'tracks.csv'}")
    import lunarsim.datasets as lds

    from .snr import frame_snr

    d0 = lds.open(ds)
    snr = frame_snr(d0[0], d0.scenario)  # of the frame: the same for every row and detector
    rows = []
    tracked: dict[str, dict[str, Any]] = {}  # tracker config -> columns: the dataset's tracks, whatever the detector
    for r in task["rows"]:
        for name in r["detectors"]:
            row = _score_row(ds, task, r, name, gen_s, tracked, snr)
            p = _row_path(out, r["point"], r["frame"], name)
            p.parent.mkdir(parents=True, exist_ok=True)
            _atomic_text(p, json.dumps(row) + "\n")
            rows.append(row)
    return rows


def _nav_for(nav_tree: dict[str, Any], sets: Sequence[str]):
    """The NavConfig of a frame's nav section with a detector variant's ``nav.*`` overrides."""
    from lunarsim.config import apply_overrides
    from lunarsim.nav.config import NavConfig

    return NavConfig.model_validate(apply_overrides({"nav": nav_tree}, sets)["nav"] if sets else nav_tree)


def _score_row(ds: Path, task: dict[str, Any], r: dict[str, Any], name: str, gen_s: float,
               tracked: dict[str, dict[str, Any]], snr: dict[str, float]) -> dict[str, Any]:
    """Score one (point, frame) with detector ``name``: detection (and matching) on the first
    image, tracking over the sequence (``tracked``: done once per tracker config and dataset)."""
    from .evaluate import score_dataset

    d = task["detectors"][name]
    nav = _nav_for(r["nav"], d["set"])
    det = "baseline" if d["folder"] is None else str(Path(d["folder"]) / task["key"])
    res = score_dataset(ds, detector=det, config=nav, match=task["match"], max_frames=1)
    row = _frame_row(r, res, gen_s, task["key"], match=task["match"], detector=name, snr=snr)
    trk = task.get("tracking")
    if trk is not None:
        ck = json.dumps(nav.tracker.model_dump(mode="json"), sort_keys=True)
        if ck not in tracked:
            tracked[ck] = track_columns(ds, nav.tracker, images=trk["images"], folder=trk["folder"], key=task["key"])
        row.update(tracked[ck])
    return row


def track_columns(ds: Path, config, *, images: int, folder: str | None, key: str) -> dict[str, Any]:
    """The tracking columns of a row: the baseline KLT tracker (``config``) or the external
    ``<folder>/<key>/tracks.csv`` over the dataset's first ``images`` images, scored against
    the range layer and true poses (:func:`lunarsim.nav.tracking.track_dataset`)."""
    from .tracking import ALIVE_AFTER, track_dataset

    tracks = None if folder is None else Path(folder) / key / "tracks.csv"
    s = track_dataset(ds, config=config, tracks=tracks, max_frames=images)["summary"]
    cols = {"track_images": s["n_frames"], "track_n_tracks": s["n_tracks"], "track_n_scored": s["n_scored"],
            "track_n_tracks_scored": s["n_tracks_scored"],
            **{f"track_alive_after_{n}": _num(s[f"alive_after_{n}"]) for n in ALIVE_AFTER if n < images},
            "track_median_length": _num(s["median_track_length"]), "track_rms_px": _num(s["rms_px"]),
            "track_median_px": _num(s["median_px"]), "track_p95_px": _num(s["p95_px"]),
            "track_frac_over_1px": _num(s["frac_tracks_over_1px"]), "track_ms_per_frame": _num(s["ms_per_frame"])}
    return cols


def run_bundle(tasks: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`run_group` for each task of a bundle, in order, in this process (one pool or
    Dask task): datasets that share a terrain and pose (same seed and image time) run one
    after another, so the producer's :class:`~lunarsim.datasets.cache.TerrainCache` builds
    their world, patch, mesh and Mitsuba scene once and only re-lights them."""
    rows = []
    for t in tasks:
        rows += run_group(t)
    return rows


def _num(v: Any) -> float:
    return math.nan if v is None else float(v)


def _frame_row(r: dict[str, Any], res: dict[str, Any], gen_s: float, key: str, *, match: bool,
               detector: str = "baseline", snr: dict[str, float] | None = None) -> dict[str, Any]:
    """One tidy results row (strict setting for detection; identification and fix, NaN when not
    scored; ``snr``: the frame's ``snr`` and ``signal_e``, :func:`lunarsim.nav.snr.frame_snr`)."""
    import lunarsim.datasets as lds

    fs = res["frames"]["strict"][0]
    ident = res["identification"]["frames"][0].row()
    ds = lds.open(res["dataset"])
    rec = ds[0].record
    row = {"point": r["point"], "frame": r["frame"], "detector": detector, **r["values"], "seed": r["seed"],
           "start_s": r["start_s"], "altitude_m": _num(rec.get("altitude_m")), "exposure_s": _num(rec.get("exposure_s")),
           **(snr or {"snr": math.nan, "signal_e": math.nan}),
           **blur_px(rec, ds.scenario.camera), "dataset": key,
           "n_detections": fs.n_detections, "n_labels": fs.n_labels, "tp": fs.tp, "fp": fs.fp, "fn": fs.fn}
    row.update({k: _num(v) for k, v in fs.rates().items()})
    row["centre_err_px_median"] = float(np.median(fs.centre_err_px)) if fs.centre_err_px.size else math.nan
    row["radius_err_px_median"] = float(np.median(fs.radius_err_px)) if fs.radius_err_px.size else math.nan
    row.update({k: ident[k] for k in ("identified", "correct", "wrong")})
    row.update({k: _num(ident[k]) for k in ("matching_rate", "false_match_rate", "position_error_m", "nees")})
    if not match:
        row.update({k: math.nan for k in ("matching_rate", "false_match_rate", "position_error_m", "nees")})
    row["fix"] = bool(math.isfinite(row["position_error_m"]))
    row.update(detect_time_s=_num(fs.time_s), match_time_s=_num(ident["match_time_s"]), generate_time_s=gen_s)
    return row


def blur_px(record: dict[str, Any], camera) -> dict[str, float]:
    """Motion blur of a frame over its exposure [px], from the shutter-open and -close poses.

    ``blur_translation_px``: image displacement of the boresight ground point
    (``footprint_center_pf_m_*``) from the camera's motion at fixed (open) attitude;
    ``blur_rotation_px``: the largest image displacement the attitude change alone causes at
    the image centre and the four outer corners (at the open position: a pointing change moves
    the centre by about ``f`` x the angle, a roll about the boresight moves the corners along
    their arc, ``2 r sin(angle / 2)`` with ``r`` the corner radius); ``blur_zoom_px``: the
    relative range change to that point times the half-diagonal of the image (radial smear at
    the corners). The prescribed blur of ``trajectory.images.blur``
    (:mod:`lunarsim.datasets.blur`) is sized with these definitions. NaN when the record lacks
    the poses (e.g. synthetic producers).
    """
    from scipy.spatial.transform import Rotation

    def vec(name, axes="xyz"):
        return np.array([float(record[f"{name}_{a}"]) for a in axes])

    nan = {"blur_translation_px": math.nan, "blur_rotation_px": math.nan, "blur_zoom_px": math.nan}
    try:
        g = vec("footprint_center_pf_m")
        p0, p1 = vec("position_open_pf_m"), vec("position_close_pf_m")
        r0, r1 = (Rotation.from_quat(vec(q, "xyzw")) for q in ("q_open_pf_from_cam", "q_close_pf_from_cam"))
    except (KeyError, TypeError, ValueError):
        return nan
    f = np.array([camera.fx, camera.fy])

    def uv(rot, p):
        x = rot.inv().apply(g - p)
        return f * x[:2] / x[2]

    # image centre and outer corners, relative to the principal point [px] -> rays -> close attitude
    w, h = 0.5 * camera.width_px, 0.5 * camera.height_px
    pts = np.array([[0.0, 0.0], [-w, -h], [w, -h], [-w, h], [w, h]])
    rays = (r1.inv() * r0).apply(np.column_stack([pts / f, np.ones(len(pts))]))
    moved = f * rays[:, :2] / rays[:, 2:]
    d0, d1 = np.linalg.norm(g - p0), np.linalg.norm(g - p1)
    half_diag = 0.5 * math.hypot(camera.width_px, camera.height_px)
    return {"blur_translation_px": float(np.linalg.norm(uv(r0, p1) - uv(r0, p0))),
            "blur_rotation_px": float(np.max(np.linalg.norm(moved - pts, axis=1))),
            "blur_zoom_px": float(abs(d1 - d0) / (0.5 * (d0 + d1)) * half_diag)}


# --------------------------------------------------------------------------- running a sweep


@dataclass
class SweepResult:
    """What :func:`run_sweep` did."""

    path: Path
    n_points: int
    n_rows: int
    scored: int
    """Rows scored by this call (the others were kept from an earlier run)."""
    seconds: float
    files: list[Path]


def _detector_tasks(sw: Sweep) -> dict[str, dict[str, Any]]:
    """name -> ``{"folder": resolved folder | None, "set": [...]}`` of every detector of the sweep."""
    return {d["name"]: {"folder": d.get("folder"), "set": d.get("set", [])} for d in sw.detector_defs()}


def _groups(sw: Sweep, out: Path, todo: Sequence[tuple], threads: int | None,
            frames_only: bool = False) -> list[dict[str, Any]]:
    """One task per dataset; ``todo``: ``(point, frame)`` (every detector) or ``(point, frame,
    detector names)``."""
    groups: dict[str, dict[str, Any]] = {}
    dets = _detector_tasks(sw)
    tracking = {"images": sw.config.track_images, "folder": sw.tracker_dir()} if sw.config.tracking else None
    for item in todo:
        i, f = item[0], item[1]
        names = list(item[2]) if len(item) > 2 else list(dets)
        fr = sw.frames[i][f]
        key = dataset_key(fr["scenario"], sw.config.producer)
        g = groups.setdefault(key, {"out": str(out), "key": key, "scenario": fr["scenario"], "threads": threads,
                                    "producer": sw.config.producer, "match": sw.config.match, "rows": [],
                                    "detectors": {n: dets[n] for n in names}, "tracking": tracking,
                                    "frames_only": frames_only})
        g["detectors"].update({n: dets[n] for n in names})
        g["rows"].append({"point": i, "frame": f, "values": sw.points[i], "seed": fr["seed"],
                          "start_s": fr["start_s"], "nav": fr["scenario"]["nav"], "detectors": names})
    return list(groups.values())


def _bundles(tasks: list[dict[str, Any]], workers: int) -> list[list[dict[str, Any]]]:
    """The dataset tasks bundled by what their frames share: the scenario seed and image time
    (with common random numbers, frame k of every point), in order of first appearance; with
    fewer bundles than twice the workers each is split in contiguous parts (each part builds
    its terrain once) so that every worker has work."""
    shared: dict[tuple[Any, Any], list[dict[str, Any]]] = {}
    for t in tasks:
        r = t["rows"][0]
        shared.setdefault((r["seed"], r["start_s"]), []).append(t)
    bundles = list(shared.values())
    parts = math.ceil(2 * workers / len(bundles)) if workers > 1 and bundles else 1
    if parts > 1:
        bundles = [b[math.ceil(j * len(b) / parts):math.ceil((j + 1) * len(b) / parts)]
                   for b in bundles for j in range(parts)]
        bundles = [b for b in bundles if b]
    return bundles


def run_sweep(path: str | Path, out: str | Path, *, sets: Iterable[str] = (), workers: int = 1,
              max_points: int | None = None, force: bool = False, figures: bool = True,
              frames_only: bool = False, scheduler: str | None = None) -> SweepResult:
    """Run (or resume) a sweep into ``out``; see the module docstring.

    Parameters
    ----------
    workers : int
        Processes generating and scoring datasets in parallel (1: in this process); with
        ``scheduler="local"`` the size of the Dask LocalCluster.
    scheduler : str, optional
        ``None``: a local process pool; ``"local"``: a Dask LocalCluster; ``"tcp://host:port"``:
        an existing Dask cluster (its workers must see ``out``). One task per dataset.
    max_points : int, optional
        Run only the first N points now (the rest on a later call).
    frames_only : bool
        Generate the frames and ``frames.csv`` only (for an external detector), score nothing.
    """
    t0 = time.perf_counter()
    if workers < 1:
        raise InputError(f"--workers = {workers!r}: expected a positive number of processes")
    if max_points is not None and max_points < 1:
        raise InputError(f"--max-points = {max_points!r}: expected a positive number of points")
    sw = load_sweep(path, sets)
    for d in sw.detector_defs() if not frames_only else []:
        if d.get("folder") is not None and not Path(d["folder"]).is_dir():
            raise ConfigError(f"{sw.source}: detector {d['name']!r}: expected 'baseline', a baseline variant or a folder "
                              f"of detection files ({d['folder']} is not a folder); --frames-only lists the frames to "
                              "detect on")
    trk = sw.tracker_dir() if sw.config.tracking else None
    if trk is not None and not frames_only and not Path(trk).is_dir():
        raise ConfigError(f"{sw.source}: tracker = {sw.config.tracker!r}: expected 'baseline' or a folder of tracks "
                          f"files ({trk} is not a folder); --frames-only lists the sequences to track")
    out = Path(out)
    _prepare_dir(out, sw.doc(), force=force)
    n = len(sw.points) if max_points is None else min(max_points, len(sw.points))
    # frame-major: the datasets of frame k (one per point) follow each other (see _bundles)
    names = [d.name for d in sw.config.detectors]
    todo = []
    for f in range(sw.config.frames_per_point):
        for i in range(n):
            missing = [d for d in names if not _row_path(out, i, f, d).is_file()]
            if frames_only or missing:
                todo.append((i, f, names if frames_only else missing))
    tasks = _groups(sw, out, todo, None if workers == 1 else max(1, (os.cpu_count() or 1) // workers), frames_only)
    bundles = _bundles(tasks, workers)
    log.info("sweep %s: %d points, %d rows to score in %d datasets (%d bundles sharing a terrain)",
             sw.config.name, n, len(todo), len(tasks), len(bundles))
    if scheduler is not None:
        _run_dask(bundles, scheduler, workers)
    elif workers == 1 or len(bundles) <= 1:
        for b in bundles:
            run_bundle(b)
    else:
        import multiprocessing as mp
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(max_workers=min(workers, len(bundles)), mp_context=mp.get_context("spawn")) as ex:
            for _ in ex.map(run_bundle, bundles):
                pass
    files = [write_frame_list(out, sw, n)]
    if frames_only:
        return SweepResult(out, n, n * sw.config.frames_per_point * len(names), 0, time.perf_counter() - t0, files)
    files += write_tables(out, sw, n)
    if figures:
        from .sweep_figures import contact_sheet, sweep_figures

        files += sweep_figures(out, sw.config)
        files += contact_sheet(out, sw, n)  # the first baseline (or variant) detector's detections
    n_rows = n * sw.config.frames_per_point * len(names)
    return SweepResult(out, n, n_rows, sum(len(t[2]) for t in todo), time.perf_counter() - t0, files)


def _run_dask(bundles: list[list[dict[str, Any]]], scheduler: str, workers: int) -> None:
    from lunarsim.datasets.parallel import _Dask

    if not bundles:
        return
    dask = _Dask(scheduler, workers)
    try:
        futures = dask.client.map(run_bundle, bundles, pure=False)
        try:
            dask.client.gather(futures)
        finally:
            dask.client.cancel(futures)
    finally:
        dask.close()


# --------------------------------------------------------------------------- tables


def read_rows(out: Path, n_points: int, frames_per_point: int,
              detectors: Sequence[str] = ("baseline",)) -> list[dict[str, Any]]:
    """The scored rows, ordered by point, frame and detector (rows of an earlier version,
    without a ``detector`` column, get the detector's name)."""
    rows = []
    for i in range(n_points):
        for f in range(frames_per_point):
            for d in detectors:
                p = _row_path(out, i, f, d)
                if p.is_file():
                    r = json.loads(p.read_text(encoding="utf-8"))
                    if "detector" not in r:
                        r = {"point": r.get("point"), "frame": r.get("frame"), "detector": d, **r}
                    rows.append(r)
    return rows


def _csv_bytes(rows: list[dict[str, Any]]) -> bytes:
    buf = io.StringIO()
    cols = list(dict.fromkeys(k for r in rows for k in r)) if rows else ["point", "frame"]
    w = csv.DictWriter(buf, fieldnames=cols, lineterminator="\n", restval="")
    w.writeheader()
    for r in rows:
        w.writerow({k: ("" if isinstance(v, float) and not math.isfinite(v) else v) for k, v in r.items()})
    return buf.getvalue().encode("utf-8")


def _ratio(a: float, b: float) -> float:
    return a / b if b > 0 else math.nan


def pooled(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Pooled rates of a set of frame rows (sums of counts, then ratios) and median errors/times."""
    s = {k: sum(int(r[k]) for r in rows) for k in ("tp", "fp", "fn", "n_detections", "identified", "correct", "wrong")}
    out: dict[str, float] = {"frames": len(rows), **s}
    out["detection_rate"] = _ratio(s["tp"], s["tp"] + s["fn"])
    out["false_detection_rate"] = _ratio(s["fp"], s["tp"] + s["fp"])
    scored = all(math.isfinite(_num(r["matching_rate"])) for r in rows)
    out["matching_rate"] = _ratio(s["correct"], s["n_detections"]) if scored else math.nan
    out["false_match_rate"] = _ratio(s["wrong"], s["identified"]) if scored else math.nan
    out["fixes"] = sum(bool(r["fix"]) for r in rows)
    for k in ("centre_err_px_median", "radius_err_px_median", "position_error_m", "detect_time_s", "match_time_s",
              "generate_time_s"):
        out[k if k.endswith("median") else f"{k}_median"] = _median(rows, k)
    if any("snr" in r for r in rows):
        out["snr_median"] = _median(rows, "snr")
    if rows and "track_rms_px" in rows[0]:
        out.update(pooled_tracking(rows))
    return out


def _median(rows: list[dict[str, Any]], k: str) -> float:
    v = np.array([_num(r.get(k)) for r in rows], float)
    v = v[np.isfinite(v)]
    return float(np.median(v)) if v.size else math.nan


def pooled_tracking(rows: list[dict[str, Any]]) -> dict[str, float]:
    """Pooled tracking figures of frame rows: the RMS error over every scored observation
    (``sqrt(sum n_i rms_i^2 / sum n_i)``), the fraction of scored tracks ever off by more than
    1 px (sum of counts, then the ratio) and medians over the frames of the other figures."""
    n = np.array([_num(r["track_n_scored"]) for r in rows])
    rms = np.array([_num(r["track_rms_px"]) for r in rows])
    ok = np.isfinite(rms) & (n > 0)
    nt = np.array([_num(r["track_n_tracks_scored"]) for r in rows])
    frac = np.array([_num(r["track_frac_over_1px"]) for r in rows])
    okf = np.isfinite(frac) & (nt > 0)
    out = {"track_rms_px": float(np.sqrt(np.sum(n[ok] * rms[ok] ** 2) / np.sum(n[ok]))) if ok.any() else math.nan,
           "track_frac_over_1px": float(np.sum(frac[okf] * nt[okf]) / np.sum(nt[okf])) if okf.any() else math.nan}
    for k in [c for c in rows[0] if c.startswith("track_alive_after_")] + [
            "track_median_length", "track_p95_px", "track_ms_per_frame"]:
        out[f"{k}_median"] = _median(rows, k)
    return out


def write_frame_list(out: Path, sw: Sweep, n_points: int) -> Path:
    """``frames.csv``: point, frame, swept values, seed, dataset key and image path (relative to
    ``out``) of every generated frame."""
    from lunarsim.datasets.writer import image_name

    rows = []
    for i in range(n_points):
        for f, fr in enumerate(sw.frames[i]):
            key = dataset_key(fr["scenario"], sw.config.producer)
            img = Path("datasets") / key / image_name(0, fr["scenario"]["output"]["image_format"])
            if (out / img).is_file():
                rows.append({"point": i, "frame": f, **sw.points[i], "seed": fr["seed"], "dataset": key,
                             "image": img.as_posix(), "detections": f"{key}/000000.json"})
                if sw.config.tracking:  # the sequence: images 0 .. track_images - 1 of the dataset
                    rows[-1].update(images=sw.config.track_images, tracks=f"{key}/tracks.csv")
    _atomic_bytes(out / "frames.csv", _csv_bytes(rows))
    return out / "frames.csv"


def write_tables(out: Path, sw: Sweep, n_points: int) -> list[Path]:
    """``results.csv``, ``results.parquet`` (pyarrow) and ``points.csv``, each written atomically."""
    names = [d.name for d in sw.config.detectors]
    rows = read_rows(out, n_points, sw.config.frames_per_point, names)
    files = [out / "results.csv", out / "points.csv"]
    _atomic_bytes(files[0], _csv_bytes(rows))
    pts = []
    for i in range(n_points):
        for d in names:
            mine = [r for r in rows if r["point"] == i and r["detector"] == d]
            if mine:
                pts.append({"point": i, "detector": d, **sw.points[i], **pooled(mine)})
    _atomic_bytes(files[1], _csv_bytes(pts))
    try:
        import pyarrow as pa
        import pyarrow.parquet as pq
    except ImportError:
        log.warning("pyarrow is not installed: results.parquet not written (pip install pyarrow)")
        return files
    if rows:
        buf = pa.BufferOutputStream()
        cols = list(dict.fromkeys(k for r in rows for k in r))  # rows of an earlier version may lack some
        pq.write_table(pa.Table.from_pylist([{k: r.get(k) for k in cols} for r in rows]), buf)
        _atomic_bytes(out / "results.parquet", buf.getvalue().to_pybytes())
        files.append(out / "results.parquet")
    return files
