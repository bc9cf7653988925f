"""Imported trajectories: CSV (t, position, quaternion) and PANGU flight files.

CSV
---
Columns ``t, x, y, z, qx, qy, qz, qw`` (a header line with exactly these names is optional;
``#`` starts a comment). t [s] strictly increasing; x, y, z [m] in the configured frame
(``pf``, ``site`` = ENU at the trajectory site, ``inertial`` = Moon-centred inertial equal to
pf at t = 0); the quaternion (scalar-last) is ``<frame>_from_body`` (or ``_from_cam``).

PANGU flight files
------------------
One ``start X Y Z yaw pitch roll`` line per frame (``#`` comments and blank lines allowed;
any other keyword is an error, so nothing is silently dropped). X, Y, Z [m] in the site frame
(ENU at the trajectory site); yaw, pitch, roll [deg] of the camera. Convention: at zero
angles the camera looks along +Y (north) with the image up along +Z and its right along +X;
then, intrinsically, yaw about the up axis (positive counter-clockwise seen from above, from
+Y towards -X), pitch about the new right-hand axis (positive nose up, so pitch = -90 looks
straight down), roll about the boresight (positive clockwise as seen from behind the camera).
``site_from_vehicle = Rz(yaw + 90 deg) Ry(-pitch) Rx(roll)`` with vehicle axes (forward, left,
up), and ``cam = (x right, y down, z forward)`` of that vehicle frame. *Evidence*: the sample
client of PANGU's public client library (``pan_protocol_lib``) places the camera at
(192.257, 192.257, 126.785) with yaw 135, pitch -25 to look at the model's origin (25.0 deg
below the horizon, exactly), and over the origin with pitch -90 to look straight down. That
fixes pitch, and fixes yaw up to one ambiguity this sample cannot resolve: "zero along +Y,
counter-clockwise" (chosen) and "zero along +X, clockwise" both fit it; the sense of roll is
not confirmed by any public source. The same convention serves ``lunarsim serve``
(lunarsim.server.conventions).
Line k is at time ``k / frame_rate_hz``.
"""

from __future__ import annotations

import csv
import logging
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from lunarsim.errors import InputError
from lunarsim.frames import SiteFrame

from .orbits import pf_from_inertial

log = logging.getLogger(__name__)

CSV_COLUMNS = ("t", "x", "y", "z", "qx", "qy", "qz", "qw")
PANGU_FIELDS = ("X", "Y", "Z", "yaw", "pitch", "roll")

#: vehicle (forward, left, up) <- cam (right, down, forward)
_VEHICLE_FROM_CAM = Rotation.from_matrix(np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]]))


@dataclass(frozen=True)
class ImportedTrajectory:
    """Samples of an imported trajectory (pf)."""

    t: NDArray[np.float64]
    position_pf: NDArray[np.float64]
    pf_from_body: Rotation
    source: str


def _number(tok: str, path, lineno: int, name: str) -> float:
    try:
        x = float(tok)
    except ValueError:
        raise InputError(f"{path}:{lineno}: field {name} = {tok!r}: expected a number") from None
    if not math.isfinite(x):
        raise InputError(f"{path}:{lineno}: field {name} = {tok!r}: expected a finite number")
    return x


def _check_times(t: list[float], lines: list[int], path) -> None:
    if len(t) < 2:
        raise InputError(f"{path}: {len(t)} trajectory sample(s): expected at least 2")
    for k in range(1, len(t)):
        if not t[k] > t[k - 1]:
            raise InputError(
                f"{path}:{lines[k]}: field t = {t[k]!r}: expected times strictly increasing "
                f"(previous {t[k - 1]!r})"
            )


def _quat_row(q: list[float], path, lineno: int) -> list[float]:
    n = math.sqrt(sum(x * x for x in q))
    if not n > 1e-12:
        raise InputError(f"{path}:{lineno}: fields qx..qw = {q!r}: expected a non-zero quaternion")
    return [x / n for x in q]


def read_csv_rows(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Parse a trajectory CSV into t (N,), positions (N, 3), quaternions (N, 4).

    Raises InputError naming the file, line number and field on any malformed value.
    """
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read trajectory CSV ({e})") from None
    t, pos, quat, lines = [], [], [], []
    header_seen = False
    for lineno, row in enumerate(csv.reader(text.splitlines()), start=1):
        cells = [c.strip() for c in row]
        if not cells or all(c == "" for c in cells) or cells[0].startswith("#"):
            continue
        if not header_seen and not t:
            header_seen = True
            try:
                float(cells[0])
            except ValueError:
                names = tuple(c.lower() for c in cells)
                if names != CSV_COLUMNS:
                    raise InputError(
                        f"{path}:{lineno}: header {','.join(cells)!r}: expected "
                        f"{','.join(CSV_COLUMNS)!r}"
                    ) from None
                continue
        if len(cells) != len(CSV_COLUMNS):
            raise InputError(
                f"{path}:{lineno}: {len(cells)} fields: expected {len(CSV_COLUMNS)} "
                f"({','.join(CSV_COLUMNS)})"
            )
        vals = [_number(c, path, lineno, name) for c, name in zip(cells, CSV_COLUMNS, strict=True)]
        t.append(vals[0])
        pos.append(vals[1:4])
        quat.append(_quat_row(vals[4:8], path, lineno))
        lines.append(lineno)
    _check_times(t, lines, path)
    return np.array(t), np.array(pos), np.array(quat)


def read_csv_trajectory(
    path: str | Path, *, frame: str, site: SiteFrame, attitude_of: str = "body",
    body_from_cam: Rotation | None = None,
) -> ImportedTrajectory:
    """Read a CSV trajectory and express it in pf (see module docstring)."""
    t, pos, q = read_csv_rows(path)
    rot = Rotation.from_quat(q)
    if frame == "site":
        pos, rot = site.to_pf(pos), site.pf_from_site * rot
    elif frame == "inertial":
        pfi = pf_from_inertial(t)
        pos, rot = pfi.apply(pos), pfi * rot
    elif frame != "pf":
        raise InputError(f"frame = {frame!r}: expected 'pf', 'site' or 'inertial'")
    if attitude_of == "camera":
        rot = rot * (body_from_cam if body_from_cam is not None else Rotation.identity()).inv()
    return ImportedTrajectory(t, pos, rot, str(path))


def site_from_cam_pangu(yaw_deg: ArrayLike, pitch_deg: ArrayLike, roll_deg: ArrayLike) -> Rotation:
    """Camera attitude in the site frame from PANGU-style yaw, pitch, roll [deg] (convention in
    the module docstring)."""
    ypr = np.stack(np.broadcast_arrays(
        np.asarray(yaw_deg, float) + 90.0, -np.asarray(pitch_deg, float), np.asarray(roll_deg, float)
    ), axis=-1).reshape(-1, 3)
    return Rotation.from_euler("ZYX", ypr, degrees=True) * _VEHICLE_FROM_CAM


def pangu_angles(site_from_cam: Rotation) -> NDArray[np.float64]:
    """Inverse of :func:`site_from_cam_pangu`: (N, 3) yaw, pitch, roll [deg]."""
    e = (site_from_cam * _VEHICLE_FROM_CAM.inv()).as_euler("ZYX", degrees=True).reshape(-1, 3)
    return np.c_[(e[:, 0] - 90.0 + 180.0) % 360.0 - 180.0, -e[:, 1], e[:, 2]]


def read_pangu_flight(path: str | Path) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Parse a PANGU flight file into positions (N, 3) [m] and angles (N, 3) [deg]."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{path}: cannot read PANGU flight file ({e})") from None
    rows = []
    for lineno, raw in enumerate(text.splitlines(), start=1):
        line = raw.split("#", 1)[0].strip()
        if not line:
            continue
        tok = line.split()
        if tok[0].lower() != "start":
            raise InputError(
                f"{path}:{lineno}: command {tok[0]!r}: expected 'start X Y Z yaw pitch roll'"
            )
        if len(tok) != 7:
            missing = PANGU_FIELDS[len(tok) - 1] if len(tok) < 7 else None
            what = f"field {missing} missing" if missing else f"{len(tok) - 1} values"
            raise InputError(
                f"{path}:{lineno}: {what}: expected 'start X Y Z yaw pitch roll' (6 numbers)"
            )
        rows.append([_number(x, path, lineno, n) for x, n in zip(tok[1:], PANGU_FIELDS, strict=True)])
    if len(rows) < 2:
        raise InputError(f"{path}: {len(rows)} 'start' line(s): expected at least 2")
    a = np.array(rows)
    return a[:, :3], a[:, 3:]


def write_pangu_flight(path: str | Path, positions_site: ArrayLike, angles_deg: ArrayLike) -> None:
    """Write a PANGU flight file (``start X Y Z yaw pitch roll`` lines)."""
    p = np.asarray(positions_site, float).reshape(-1, 3)
    a = np.asarray(angles_deg, float).reshape(-1, 3)
    lines = [f"start {x:.6f} {y:.6f} {z:.6f} {yw:.9f} {pt:.9f} {rl:.9f}" for (x, y, z), (yw, pt, rl) in zip(p, a, strict=True)]
    Path(path).write_text("\n".join(lines) + "\n", encoding="utf-8")


def load_imported(motion, site: SiteFrame, *, base_dir=None, body_from_cam: Rotation | None = None) -> ImportedTrajectory:
    """Load the file of a ``csv`` or ``pangu_flight`` motion section."""
    path = Path(motion.file)
    if not path.is_absolute() and base_dir is not None:
        path = Path(base_dir) / path
    if not path.exists():
        raise InputError(f"trajectory.motion.file = {str(path)!r}: file not found")
    if motion.kind == "csv":
        return read_csv_trajectory(
            path, frame=motion.frame, site=site, attitude_of=motion.attitude_of, body_from_cam=body_from_cam
        )
    pos, ang = read_pangu_flight(path)
    t = np.arange(len(pos)) / motion.frame_rate_hz
    pf_from_cam = site.pf_from_site * site_from_cam_pangu(ang[:, 0], ang[:, 1], ang[:, 2])
    cam_from_body = (body_from_cam if body_from_cam is not None else Rotation.identity()).inv()
    return ImportedTrajectory(t, site.to_pf(pos), pf_from_cam * cam_from_body, str(path))
