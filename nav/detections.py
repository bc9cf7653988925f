"""Crater detections: the container, its file formats, and the detector interface.

Any detector - the baseline of :mod:`lunarsim.nav.detector`, a CNN, OpenCV code - is scored by
writing one file per frame in either format below; lunarsim need not be imported to write them.

File schema (version 1)
-----------------------
Pixel convention: (u, v) = (column, row), the centre of the top-left pixel is (0, 0).

===============  ========  =========  ===================================================
column / key     type      required   meaning
===============  ========  =========  ===================================================
``u_px``         float     yes        ellipse centre, column [px]
``v_px``         float     yes        ellipse centre, row [px]
``a_px``         float     yes        semi-major axis [px], > 0
``b_px``         float     yes        semi-minor axis [px], > 0 (if b > a the two are swapped
                                      and the angle turned by 90 deg)
``angle_rad``    float     no (0)     major-axis direction from +u towards +v [rad]; any
                                      value, stored modulo pi in [0, pi)
``confidence``   float     no (1)     detector score, finite (higher = more confident)
``catalog_id``   int64     no (-1)    catalog crater id assigned by an identification step
                                      (-1: not identified)
===============  ========  =========  ===================================================

CSV: a header line naming the columns (any order, extra columns ignored), one detection per
line; empty lines and lines starting with ``#`` are skipped. JSON::

    {"schema": "lunarsim.detections", "version": 1, "frame": "000012",
     "detections": [{"u_px": 10.5, "v_px": 20.0, "a_px": 6.0, "b_px": 5.5,
                     "angle_rad": 0.3, "confidence": 0.9}, ...]}

(``schema``, ``version`` and ``frame`` are optional; a bare list of detection objects is also
accepted.) ``frame``, when present, must name the frame the file is scored for (``lunarsim score``
reads ``000012.json`` for frame 12): the integer 12 or a decimal string such as ``"000012"``;
another value is an error. ``catalog_id`` must fit int64. A malformed file raises :class:`~lunarsim.errors.InputError` naming the file, the
line and the field.
"""

from __future__ import annotations

import csv
import io
import json
import json.decoder
import json.scanner
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, runtime_checkable

import numpy as np

from lunarsim.errors import InputError, OutputError

SCHEMA = "lunarsim.detections"
SCHEMA_VERSION = 1
REQUIRED = ("u_px", "v_px", "a_px", "b_px")
OPTIONAL = {"angle_rad": 0.0, "confidence": 1.0, "catalog_id": -1}
COLUMNS = (*REQUIRED, "angle_rad", "confidence", "catalog_id")


def _f64(x, n: int | None = None) -> np.ndarray:
    try:
        a = np.asarray(x, dtype=np.float64).reshape(-1)
    except (TypeError, ValueError) as e:
        raise InputError(f"detection column: {e}: expected numbers") from None
    if n is None or a.size == n:
        return a
    if a.size != 1:
        raise InputError(f"detection column of {a.size} values: expected {n} values (or one to broadcast)")
    return np.full(n, a[0])


@dataclass(frozen=True, eq=False)
class CraterDetections:
    """Detected crater rim ellipses in one image, as columns of length N.

    Attributes
    ----------
    u_px, v_px : (N,) float64
        Ellipse centre, column and row [px] (top-left pixel centre at (0, 0)).
    a_px, b_px : (N,) float64
        Semi-axes [px], a >= b > 0.
    angle_rad : (N,) float64
        Major-axis direction from +u towards +v, in [0, pi).
    confidence : (N,) float64
        Detector score (higher = more confident).
    catalog_id : (N,) int64
        Catalog id assigned by an identification step; -1 where none.

    The constructor normalises (a < b swapped, angle wrapped) and validates; use
    :meth:`from_arrays` with scalars or lists.
    """

    u_px: np.ndarray
    v_px: np.ndarray
    a_px: np.ndarray
    b_px: np.ndarray
    angle_rad: np.ndarray
    confidence: np.ndarray = field(default=None)  # type: ignore[assignment]
    catalog_id: np.ndarray = field(default=None)  # type: ignore[assignment]

    def __post_init__(self):
        n = np.asarray(self.u_px).reshape(-1).size
        cols = {
            "u_px": _f64(self.u_px),
            "v_px": _f64(self.v_px, n),
            "a_px": _f64(self.a_px, n),
            "b_px": _f64(self.b_px, n),
            "angle_rad": _f64(self.angle_rad, n),
            "confidence": _f64(1.0 if self.confidence is None else self.confidence, n),
        }
        cid = as_int64_ids(-1 if self.catalog_id is None else self.catalog_id, "catalog_id")
        if cid.size not in (1, n):
            raise InputError(f"catalog_id: expected {n} values, got {cid.size}")
        cols["catalog_id"] = np.broadcast_to(cid, (n,)).copy()
        for name, col in cols.items():
            if col.shape != (n,):
                raise InputError(f"{name}: expected {n} values, got shape {col.shape}")
            if name != "catalog_id" and not np.all(np.isfinite(col)):
                i = int(np.flatnonzero(~np.isfinite(col))[0])
                raise bad_value_at(name, i, col[i], "a finite number")
        for name in ("a_px", "b_px"):
            bad = ~(cols[name] > 0)
            if bad.any():
                i = int(np.flatnonzero(bad)[0])
                raise bad_value_at(name, i, cols[name][i], "a positive number of pixels")
        a, b, ang = cols["a_px"], cols["b_px"], cols["angle_rad"]
        swap = b > a
        cols["a_px"], cols["b_px"] = np.where(swap, b, a), np.where(swap, a, b)
        cols["angle_rad"] = np.mod(np.where(swap, ang + 0.5 * np.pi, ang), np.pi)
        for name, col in cols.items():
            col.setflags(write=False)
            object.__setattr__(self, name, col)

    # -- construction ------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, u_px, v_px, a_px, b_px, angle_rad=0.0, confidence=1.0, catalog_id=-1):
        """Build from array-likes (scalars broadcast to the length of ``u_px``)."""
        return cls(u_px, v_px, a_px, b_px, angle_rad, confidence, catalog_id)

    @classmethod
    def empty(cls) -> CraterDetections:
        """No detections."""
        z = np.zeros(0)
        return cls(z, z, z, z, z, z, np.zeros(0, np.int64))

    @classmethod
    def from_table(cls, table: Mapping[str, Any]) -> CraterDetections:
        """From a mapping of columns (dict of arrays, structured array, data frame)."""
        cols = {k: table[k] for k in REQUIRED}
        for k, default in OPTIONAL.items():
            try:
                cols[k] = table[k]
            except (KeyError, ValueError, IndexError):
                cols[k] = default
        return cls(**cols)

    # -- container protocol --------------------------------------------------------------
    def __len__(self) -> int:
        return int(self.u_px.size)

    def __repr__(self) -> str:
        return f"CraterDetections(N={len(self)})"

    def subset(self, index) -> CraterDetections:
        """Rows selected by a boolean mask or an integer index array."""
        return CraterDetections(**{k: getattr(self, k)[index] for k in COLUMNS})

    @property
    def radius_px(self) -> np.ndarray:
        """Equivalent radius sqrt(a b) [px], (N,) float64."""
        return np.sqrt(self.a_px * self.b_px)

    @property
    def diameter_px(self) -> np.ndarray:
        """Equivalent diameter 2 sqrt(a b) [px], (N,) float64."""
        return 2.0 * self.radius_px

    def canonical_order(self) -> np.ndarray:
        """Permutation sorting the rows by (u, v, a, b, angle, confidence, catalog_id)."""
        keys = [getattr(self, k) for k in reversed(COLUMNS)]
        return np.lexsort(keys)

    def to_table(self) -> dict[str, np.ndarray]:
        """Columns as a dict of arrays (copies)."""
        return {k: np.array(getattr(self, k)) for k in COLUMNS}

    def to_records(self) -> list[dict[str, Any]]:
        """One dict per detection (plain Python numbers)."""
        t = self.to_table()
        return [
            {k: (int(t[k][i]) if k == "catalog_id" else float(t[k][i])) for k in COLUMNS}
            for i in range(len(self))
        ]

    # -- files -----------------------------------------------------------------------------
    def to_csv(self, path: str | Path) -> None:
        """Write the CSV form (header + one line per detection, full float precision)."""
        buf = io.StringIO()
        w = csv.writer(buf, lineterminator="\n")
        w.writerow(COLUMNS)
        for rec in self.to_records():
            w.writerow([repr(rec[k]) if k != "catalog_id" else str(rec[k]) for k in COLUMNS])
        _write_text(path, buf.getvalue())

    def to_json(self, path: str | Path | None = None, *, frame: str | None = None) -> str:
        """The JSON form; written to ``path`` when given. Returns the text."""
        doc: dict[str, Any] = {"schema": SCHEMA, "version": SCHEMA_VERSION}
        if frame is not None:
            doc["frame"] = str(frame)
        doc["detections"] = self.to_records()
        text = json.dumps(doc, indent=1) + "\n"
        if path is not None:
            _write_text(path, text)
        return text

    @classmethod
    def from_csv(cls, path: str | Path) -> CraterDetections:
        """Read the CSV form (see the module docstring); errors name file, line and field."""
        path = Path(path)
        text = _read_text(path)
        lines = [(i + 1, ln) for i, ln in enumerate(text.splitlines())]
        lines = [(i, ln) for i, ln in lines if ln.strip() and not ln.lstrip().startswith("#")]
        if not lines:
            raise InputError(f"{path}: empty detection file: expected a header line naming {', '.join(REQUIRED)}")
        header_line, header = lines[0]
        names = [h.strip() for h in next(csv.reader([header]))]
        missing = [k for k in REQUIRED if k not in names]
        if missing:
            raise InputError(
                f"{path}, line {header_line}: header lacks column(s) {', '.join(missing)}: "
                f"expected at least {', '.join(REQUIRED)} (optional {', '.join(OPTIONAL)})"
            )
        rows = []
        for lineno, ln in lines[1:]:
            values = next(csv.reader([ln]))
            if len(values) != len(names):
                raise InputError(f"{path}, line {lineno}: {len(values)} fields: expected {len(names)} (as in the header)")
            rec = dict(zip(names, values, strict=True))
            rows.append((lineno, rec))
        return _from_rows(path, rows)

    @classmethod
    def from_json(cls, path: str | Path, *, frame: int | None = None) -> CraterDetections:
        """Read the JSON form (see the module docstring); errors name file, line and field.

        ``frame``: the frame index the file is read for; a ``frame`` key naming another
        frame is an error.
        """
        path = Path(path)
        text = _read_text(path)
        try:
            doc = _json_with_lines(text)
        except json.JSONDecodeError as e:
            raise InputError(f"{path}, line {e.lineno}, column {e.colno}: invalid JSON: {e.msg}") from None
        if isinstance(doc, dict):
            if "schema" in doc and doc["schema"] != SCHEMA:
                raise InputError(f"{path}, line {doc.get('_line', 1)}: schema = {doc['schema']!r}: expected {SCHEMA!r}")
            if "version" in doc and doc["version"] != SCHEMA_VERSION:
                raise InputError(f"{path}: version = {doc['version']!r}: expected {SCHEMA_VERSION}")
            if "detections" not in doc:
                raise InputError(f"{path}, line 1: no 'detections' key: expected an object with a 'detections' list")
            dets = doc["detections"]
        else:
            dets = doc
        if not isinstance(dets, list):
            raise InputError(f"{path}: detections is {_json_kind(dets)}: expected a list of detection objects")
        rows = []
        for i, rec in enumerate(dets):
            line = getattr(rec, "line", None)
            if not isinstance(rec, dict):
                raise InputError(f"{path}: detections[{i}] is {_json_kind(rec)}: expected an object with "
                                 f"{', '.join(REQUIRED)}")
            rows.append((line, {k: v for k, v in rec.items()}))
        if frame is not None and isinstance(doc, dict) and "frame" in doc:
            _check_frame(path, doc["frame"], frame)
        return _from_rows(path, rows, json_mode=True)

    @classmethod
    def read(cls, path: str | Path, *, frame: int | None = None) -> CraterDetections:
        """Read a ``.csv`` or ``.json`` detection file (chosen by the suffix).

        ``frame``: the frame index the file is read for (checked against a JSON ``frame``).
        """
        suffix = Path(path).suffix.lower()
        if suffix == ".csv":
            return cls.from_csv(path)
        if suffix == ".json":
            return cls.from_json(path, frame=frame)
        raise bad_value_at_file(path)

    def write(self, path: str | Path) -> None:
        """Write ``.csv`` or ``.json`` (chosen by the suffix)."""
        suffix = Path(path).suffix.lower()
        if suffix == ".csv":
            self.to_csv(path)
        elif suffix == ".json":
            self.to_json(path)
        else:
            raise bad_value_at_file(path)


INT64_MIN, INT64_MAX = -(2**63), 2**63 - 1
INT64_RANGE = f"an integer in the int64 range [{INT64_MIN}, {INT64_MAX}]"
FLOAT_EXACT_INT = 2**53  # float64 holds every integer up to this exactly


def as_int64_ids(x, name: str) -> np.ndarray:
    """(K,) int64 from integer-valued input, exactly, or InputError naming the first bad value.

    Lists are inspected element by element (numpy would turn ``[7, 2**63]`` into float64 and
    ``[7, 2**64]`` into objects); floats must be integral and below 2**53 in magnitude.
    """
    a = np.asarray(x) if isinstance(x, np.ndarray) else np.asarray(x, dtype=object)
    a = a.reshape(-1)
    if a.dtype.kind in "ib" or (a.dtype.kind == "u" and a.dtype.itemsize < 8):
        return a.astype(np.int64)
    out = np.empty(a.size, np.int64)
    for i, v in enumerate(a.tolist()):
        if isinstance(v, float):
            if not (math.isfinite(v) and v.is_integer()):
                raise bad_value_at(name, i, v, "an integer")
            if abs(v) > FLOAT_EXACT_INT:
                raise bad_value_at(name, i, v, f"{INT64_RANGE}, given as an integer (a float holds integers "
                                   f"exactly only up to 2**53)")
            v = int(v)
        if isinstance(v, bool) or not isinstance(v, int):
            raise bad_value_at(name, i, v, "an integer")
        if not INT64_MIN <= v <= INT64_MAX:
            raise bad_value_at(name, i, v, INT64_RANGE)
        out[i] = v
    return out


def bad_value_at(name: str, index: int, value, allowed: str) -> InputError:
    return InputError(f"{name}[{index}] = {value!r}: expected {allowed}")


def bad_value_at_file(path) -> InputError:
    return InputError(f"{path}: detection file suffix {Path(path).suffix!r}: expected '.csv' or '.json'")


def _read_text(path: Path) -> str:
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(f"{path}: detection file not found") from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read detection file: {e}") from None


def _write_text(path: str | Path, text: str) -> None:
    path = Path(path)
    tmp = path.with_name(f".{path.name}.tmp")
    try:
        tmp.write_text(text, encoding="utf-8")
        tmp.replace(path)
    except OSError as e:
        raise OutputError(f"{path}: cannot write detections: {e}") from None


def _json_kind(x) -> str:
    """What a decoded JSON value is, in JSON's terms (never a Python class name)."""
    if x is None:
        return "null"
    if isinstance(x, bool):
        return f"a boolean ({'true' if x else 'false'})"
    if isinstance(x, int | float):
        return f"a number ({x!r})"
    if isinstance(x, str):
        return f"a string ({x!r})"
    if isinstance(x, list):
        return "a list"
    return "an object"


def _check_frame(path: Path, value, index: int) -> None:
    """A JSON ``frame`` must name frame ``index``: that integer or its decimal string ('000012')."""
    ok = (isinstance(value, int) and not isinstance(value, bool) and value == index) or (
        isinstance(value, str) and value.strip().isdecimal() and int(value) == int(index))
    if not ok:
        raise InputError(f"{path}: frame = {value!r} contradicts the file, which is read for frame {index}: "
                         f"expected {index} (or {index:06d}) or no 'frame' key")


class _LineDict(dict):
    """A dict that remembers the line of its opening brace."""

    line: int | None = None


def _json_with_lines(text: str):
    """``json.loads`` whose objects are :class:`_LineDict` carrying their line number."""
    dec = json.JSONDecoder()
    newlines = np.flatnonzero(np.frombuffer(text.encode("utf-32-le"), dtype=np.uint32) == 10)

    def parse_object(s_and_end, strict, scan_once, object_hook, object_pairs_hook, memo=None, _w=None):
        start = s_and_end[1] - 1
        obj, end = json.decoder.JSONObject(s_and_end, strict, scan_once, object_hook, object_pairs_hook, memo)
        d = _LineDict(obj)
        d.line = int(np.searchsorted(newlines, start)) + 1
        return d, end

    dec.parse_object = parse_object
    dec.scan_once = json.scanner.py_make_scanner(dec)
    return dec.decode(text)


def _number(path: Path, line, where: str, key: str, value, *, integer: bool = False, json_mode: bool = False):
    loc = f"{path}, line {line}" if line is not None else f"{path}"
    if json_mode and (isinstance(value, bool) or not isinstance(value, int | float)):
        raise InputError(f"{loc}: {where}{key} = {value!r}: expected {'an integer' if integer else 'a number'}")
    try:
        x = int(value) if integer and not isinstance(value, float) else float(value)
    except (TypeError, ValueError):
        raise InputError(f"{loc}: {where}{key} = {value!r}: expected {'an integer' if integer else 'a number'}") from None
    if integer and isinstance(x, float):
        if not float(x).is_integer():
            raise InputError(f"{loc}: {where}{key} = {value!r}: expected an integer")
        if abs(x) > FLOAT_EXACT_INT:
            raise InputError(f"{loc}: {where}{key} = {value!r}: expected {INT64_RANGE} written as an integer "
                             "(a float holds integers exactly only up to 2**53)")
        x = int(x)
    if integer and not INT64_MIN <= x <= INT64_MAX:
        raise InputError(f"{loc}: {where}{key} = {value!r}: expected {INT64_RANGE}")
    if not integer and not math.isfinite(x):
        raise InputError(f"{loc}: {where}{key} = {value!r}: expected a finite number")
    if key in ("a_px", "b_px") and not x > 0:
        raise InputError(f"{loc}: {where}{key} = {value!r}: expected a positive number of pixels")
    return x


def _from_rows(path: Path, rows: Iterable[tuple[int | None, dict]], *, json_mode: bool = False) -> CraterDetections:
    cols: dict[str, list] = {k: [] for k in COLUMNS}
    for i, (line, rec) in enumerate(rows):
        where = f"detections[{i}]." if json_mode else ""
        for k in COLUMNS:
            if k not in rec or (not json_mode and k in OPTIONAL and str(rec[k]).strip() == ""):
                if k in OPTIONAL:
                    cols[k].append(OPTIONAL[k])
                    continue
                raise InputError(f"{path}, line {line}: {where}{k} missing: expected a number")
            cols[k].append(_number(path, line, where, k, rec[k], integer=k == "catalog_id", json_mode=json_mode))
    if not cols["u_px"]:
        return CraterDetections.empty()
    return CraterDetections(**{k: np.asarray(v) for k, v in cols.items()})


# -- the detector interface ----------------------------------------------------------------


@dataclass(frozen=True)
class DetectionMeta:
    """What a flight system knows when it looks at one image.

    Attributes
    ----------
    sun_dir_px : (2,) float or None
        Unit vector (du, dv) in the image pointing towards the Sun: the image-plane direction
        of the sun vector at the imaged ground (from a boulder's cast shadow towards its lit
        face). Inside a crater the shaded wall lies on this side and the lit wall on the other.
        None: the detector estimates it.
    fx, fy, cx, cy : float or None
        Pinhole intrinsics [px] (OpenCV).
    exposure_s : float or None
        Exposure time [s].
    sun_elevation_rad : float or None
        Sun elevation above the local horizon at the imaged ground [rad], if known.
    up_cam : (3,) float or None
        Unit local vertical (up, away from the Moon's centre) at the imaged ground in the
        camera frame (OpenCV: x right, y down, z boresight), from the attitude and position
        knowledge, if known: the detector rectifies oblique views to nadir with it
        (``DetectorConfig.rectify_min_off_nadir_deg``).
    """

    sun_dir_px: tuple[float, float] | None = None
    fx: float | None = None
    fy: float | None = None
    cx: float | None = None
    cy: float | None = None
    exposure_s: float | None = None
    sun_elevation_rad: float | None = None
    up_cam: tuple[float, float, float] | None = None

    def __post_init__(self):
        if self.up_cam is not None:
            u = np.asarray(self.up_cam, dtype=np.float64).reshape(-1)
            n = float(np.linalg.norm(u)) if u.size == 3 else 0.0
            if u.size != 3 or not np.isfinite(n) or n <= 0:
                raise InputError(f"up_cam = {self.up_cam!r}: expected a non-zero finite 3-vector (x, y, z) "
                                 "in the camera frame")
            object.__setattr__(self, "up_cam", tuple(float(x) for x in u / n))
        if self.sun_dir_px is not None:
            d = np.asarray(self.sun_dir_px, dtype=np.float64).reshape(-1)
            n = float(np.hypot(*d)) if d.size == 2 else 0.0
            if d.size != 2 or not np.isfinite(n) or n <= 0:
                raise InputError(f"sun_dir_px = {self.sun_dir_px!r}: expected a non-zero 2-vector (du, dv)")
            object.__setattr__(self, "sun_dir_px", (float(d[0] / n), float(d[1] / n)))

    @classmethod
    def from_sun_azimuth(cls, azimuth_rad: float, **kw) -> DetectionMeta:
        """Sun azimuth in the image: angle of :attr:`sun_dir_px` from +u towards +v [rad]."""
        return cls(sun_dir_px=(math.cos(azimuth_rad), math.sin(azimuth_rad)), **kw)

    @property
    def sun_azimuth_px_rad(self) -> float | None:
        """Angle of :attr:`sun_dir_px` from +u towards +v [rad], or None."""
        if self.sun_dir_px is None:
            return None
        return math.atan2(self.sun_dir_px[1], self.sun_dir_px[0])


def sun_direction_in_image(sun_dir_cam, fx: float, fy: float, cx: float, cy: float,
                           at_px=None, *, depth: float = 1.0) -> tuple[float, float]:
    """Image-plane direction of the sun vector at a pixel (pinhole, no distortion).

    Parameters
    ----------
    sun_dir_cam : (3,) float
        Unit vector towards the Sun in the camera frame (OpenCV: x right, y down, z boresight).
    fx, fy, cx, cy : float
        Intrinsics [px].
    at_px : (2,) float, optional
        Pixel (u, v) of the imaged ground point; default the principal point.
    depth : float
        Depth of that point along z (any positive value; only the direction matters).

    Returns
    -------
    (du, dv) : tuple of float
        Unit vector for :attr:`DetectionMeta.sun_dir_px`.
    """
    s = np.asarray(sun_dir_cam, dtype=np.float64)
    u, v = (cx, cy) if at_px is None else at_px
    p = np.array([(u - cx) / fx, (v - cy) / fy, 1.0]) * depth
    q = p + 1e-3 * depth * s
    du = fx * q[0] / q[2] - fx * p[0] / p[2]
    dv = fy * q[1] / q[2] - fy * p[1] / p[2]
    n = math.hypot(du, dv)
    if not n > 0:
        raise InputError(f"sun_dir_cam = {tuple(s)!r}: along the line of sight, no direction in the image")
    return (du / n, dv / n)


@runtime_checkable
class Detector(Protocol):
    """Anything with ``detect(image, meta) -> CraterDetections``.

    ``image`` is a 2-D array (rows, columns) of DN or radiance, any numeric dtype;
    ``meta`` a :class:`DetectionMeta` (or None when nothing is known).
    """

    def detect(self, image: np.ndarray, meta: DetectionMeta | None = None) -> CraterDetections: ...
