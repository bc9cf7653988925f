"""Truth trajectories: position, velocity, attitude, angular rate and specific force at any t.

A :class:`Trajectory` is a chain of translational segments (lunarsim.datasets.orbits,
lunarsim.datasets.guidance, imported splines) plus an attitude profile. Everything is
vectorised over time arrays.

Frames and conventions
----------------------
- ``inertial``: Moon-centred inertial, equal to ``pf`` at trajectory time t = 0; the Moon
  rotates about +z at 2 pi / 27.321661 d (lunarsim.datasets.orbits).
- ``position_pf`` [m] float64 and ``velocity_pf`` [m/s] (relative to the rotating Moon).
- ``pf_from_body``: attitude (Rotation). Body frame: +z_body is the thrust axis (the engine
  pushes the vehicle along +z_body; "up" through the deck once landed); +y_body is the
  right-hand side of the flight direction (minus the orbit normal, ``-(r x v)`` at PDI
  during the descent); +x_body = y_body x z_body.
- ``body_from_cam``: camera mount (OpenCV camera: x right, y down, z boresight); default
  boresight along -z_body tilted by ``camera_tilt_deg`` towards +x_body, image x along
  +y_body, which gives upright forward-down views in the braking phase.
- ``angular_rate_body`` [rad/s]: angular velocity of the body with respect to the *inertial*
  frame, in body axes (what a gyro measures), by central differences of the attitude.
- ``specific_force_body`` [m/s^2]: non-gravitational acceleration (thrust / mass; the
  ground's support force once landed), in body axes (what an accelerometer measures).
- Impulsive burns (DOI) are velocity jumps; the state at the burn time is the post-burn one
  and :attr:`Trajectory.impulses` lists them (the IMU adds them to its velocity increments).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.interpolate import CubicSpline
from scipy.spatial.transform import Rotation, Slerp

from lunarsim.errors import ConfigError, InputError
from lunarsim.frames import MOON, Body, SiteFrame

from .config import (
    AttitudeConfig,
    CircularOrbitMotion,
    CsvMotion,
    DescentOrbitMotion,
    ImageTimesConfig,
    MissionMotion,
    PanguFlightMotion,
    PoweredDescentMotion,
    TrajectoryConfig,
)
from .guidance import DescentDesign, PoweredDescentSegment, build_phases, design_descent
from .orbits import (
    MOON_ROTATION_RATE,
    OMEGA_VEC,
    Segment,
    circular_speed,
    coast_segment,
    gravity,
    inertial_to_pf,
    period,
    pf_from_inertial,
    pf_to_inertial,
    plane_over_site,
    rot_z,
    state_on_plane,
    vis_viva,
)

log = logging.getLogger(__name__)

#: Half step of the central difference giving the angular rate [s].
RATE_STEP_S = 1e-3


@dataclass(frozen=True)
class State:
    """Truth at N times (all arrays float64, first axis N).

    Attributes
    ----------
    t : (N,) [s]
    position_pf : (N, 3) [m]
    velocity_pf : (N, 3) [m/s], relative to the rotating Moon
    pf_from_body : Rotation (N)
    angular_rate_body : (N, 3) [rad/s], body w.r.t. inertial, body axes
    specific_force_body : (N, 3) [m/s^2]
    position_i, velocity_i : (N, 3), Moon-centred inertial
    mass_kg : (N,) (NaN where not modelled)
    """

    t: NDArray[np.float64]
    position_pf: NDArray[np.float64]
    velocity_pf: NDArray[np.float64]
    pf_from_body: Rotation
    angular_rate_body: NDArray[np.float64]
    specific_force_body: NDArray[np.float64]
    position_i: NDArray[np.float64]
    velocity_i: NDArray[np.float64]
    mass_kg: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.t)

    @property
    def inertial_from_body(self) -> Rotation:
        return pf_from_inertial(self.t).inv() * self.pf_from_body


# ----------------------------------------------------------------------------- attitude


def _unit(x: NDArray) -> NDArray:
    return x / np.linalg.norm(x, axis=-1, keepdims=True)


def _frame(z: NDArray, y_hint: NDArray) -> NDArray:
    """(N, 3, 3) matrices with columns (x, y, z): z given, y the part of y_hint normal to z."""
    z = _unit(z)
    y = _unit(y_hint - np.sum(y_hint * z, axis=1, keepdims=True) * z)
    x = np.cross(y, z)
    return np.stack([x, y, z], axis=2)


def body_from_cam_mount(config: AttitudeConfig) -> Rotation:
    """The camera mount ``body_from_cam`` of an attitude section."""
    if config.camera_mount_xyzw is not None:
        q = np.asarray(config.camera_mount_xyzw, dtype=np.float64)
        if not np.linalg.norm(q) > 0:
            raise ConfigError("trajectory.attitude.camera_mount_xyzw: expected a non-zero quaternion")
        return Rotation.from_quat(q / np.linalg.norm(q))
    tau = math.radians(config.camera_tilt_deg)
    z = np.array([math.sin(tau), 0.0, -math.cos(tau)])
    x = np.array([0.0, 1.0, 0.0])
    return Rotation.from_matrix(np.column_stack([x, np.cross(z, x), z]))


@dataclass
class Kinematics:
    """What an attitude law may look at (all pf, (N, ...))."""

    t: NDArray[np.float64]
    r: NDArray[np.float64]
    v: NDArray[np.float64]
    f: NDArray[np.float64]
    normal: NDArray[np.float64]


AttitudeLaw = Callable[[Kinematics], Rotation]


def _forward(k: Kinematics) -> NDArray:
    """Horizontal flight direction normal x r_hat (N, 3)."""
    return _unit(np.cross(k.normal, _unit(k.r)))


# The attitude laws are small callable classes rather than closures so that a Trajectory
# pickles (the frame plan travels to worker processes once instead of being rebuilt there).


@dataclass(frozen=True)
class NadirLaw:
    """Camera boresight to nadir, image up along the flight direction; ``off_nadir_rad`` tilts
    the boresight from nadir towards the flight direction (image top towards the horizon)."""

    cam_from_body: Rotation
    off_nadir_rad: float = 0.0

    def __call__(self, k: Kinematics) -> Rotation:
        nadir, fwd = -_unit(k.r), _forward(k)
        b = nadir if self.off_nadir_rad == 0 else math.cos(self.off_nadir_rad) * nadir + math.sin(self.off_nadir_rad) * fwd
        pf_from_cam = Rotation.from_matrix(_frame(b, -fwd))
        return pf_from_cam * self.cam_from_body


@dataclass(frozen=True)
class TargetLaw:
    """Camera boresight at the target; beyond ``max_off_nadir_deg - 15`` the off-nadir angle
    saturates smoothly at ``max_off_nadir_deg`` (the site below the horizon: near nadir)."""

    cam_from_body: Rotation
    target_pf: NDArray
    max_off_nadir_deg: float = 60.0
    aim_offset_m: float = 1.0

    def __call__(self, k: Kinematics) -> Rotation:
        psi_max = math.radians(self.max_off_nadir_deg)
        psi0 = psi_max - math.radians(15.0)
        rh = _unit(k.r)
        nadir = -rh
        to_t = _unit(self.target_pf - k.r - self.aim_offset_m * rh)
        psi = np.arccos(np.clip(np.sum(nadir * to_t, axis=1), -1.0, 1.0))
        sat = psi0 + (psi_max - psi0) * np.tanh((psi - psi0) / (psi_max - psi0))
        psi_c = np.where(psi > psi0, sat, psi)
        axis = np.cross(nadir, to_t)
        an = np.linalg.norm(axis, axis=1, keepdims=True)
        axis = np.where(an > 1e-12, axis / np.maximum(an, 1e-300), k.normal)
        b = Rotation.from_rotvec(axis * psi_c[:, None]).apply(nadir)
        pf_from_cam = Rotation.from_matrix(_frame(b, -_forward(k)))
        return pf_from_cam * self.cam_from_body


@dataclass(frozen=True)
class ThrustLaw:
    """+z_body along the specific force, +y_body = -normal; coasting: camera at nadir."""

    cam_from_body: Rotation
    min_force_m_s2: float = 1e-3

    def __call__(self, k: Kinematics) -> Rotation:
        fn = np.linalg.norm(k.f, axis=1)
        powered = fn > self.min_force_m_s2
        z = np.where(powered[:, None], k.f, _unit(k.r))
        m = _frame(z, -k.normal)
        out = Rotation.from_matrix(m)
        if (~powered).any():
            q = out.as_quat()
            q[~powered] = NadirLaw(self.cam_from_body)(_sub(k, ~powered)).as_quat()
            out = Rotation.from_quat(q)
        return out


def _sub(k: Kinematics, sel) -> Kinematics:
    return Kinematics(k.t[sel], k.r[sel], k.v[sel], k.f[sel], k.normal[sel])


@dataclass(frozen=True)
class TableLaw:
    """Slerp through (times, ``frame_from_body``); clamped outside; frame 'pf' or 'inertial'."""

    times: NDArray
    frame_from_body: Rotation
    frame: str

    def __call__(self, k: Kinematics) -> Rotation:
        rot = Slerp(self.times, self.frame_from_body)(np.clip(k.t, self.times[0], self.times[-1]))
        if self.frame == "inertial":
            rot = pf_from_inertial(k.t) * rot
        return rot


def nadir_law(cam_from_body: Rotation, off_nadir_rad: float = 0.0) -> AttitudeLaw:
    """Camera boresight to nadir (or ``off_nadir_rad`` from it, forward), image up along the
    flight direction."""
    return NadirLaw(cam_from_body, float(off_nadir_rad))


def target_law(
    cam_from_body: Rotation, target_pf: NDArray, *, max_off_nadir_deg: float = 60.0,
    aim_offset_m: float = 1.0,
) -> AttitudeLaw:
    """Camera boresight at the target (:class:`TargetLaw`)."""
    return TargetLaw(cam_from_body, np.asarray(target_pf, dtype=np.float64), max_off_nadir_deg, aim_offset_m)


def thrust_law(cam_from_body: Rotation, *, min_force_m_s2: float = 1e-3) -> AttitudeLaw:
    """+z_body along the specific force (:class:`ThrustLaw`)."""
    return ThrustLaw(cam_from_body, min_force_m_s2)


def table_law(times: NDArray, frame_from_body: Rotation, frame: str) -> AttitudeLaw:
    """Slerp through (times, ``frame_from_body``); clamped outside; frame 'pf' or 'inertial'."""
    times = np.asarray(times, dtype=np.float64)
    if len(times) == 1:
        times = np.r_[times, times[0] + 1.0]
        frame_from_body = Rotation.concatenate([frame_from_body, frame_from_body])
    Slerp(times, frame_from_body)  # validates now, not at the first call
    return TableLaw(times, frame_from_body, frame)


# ----------------------------------------------------------------------------- trajectory


@dataclass
class Trajectory:
    """A truth trajectory.

    Parameters
    ----------
    segments : list of Segment
        Contiguous translational pieces, sorted by time.
    attitude : AttitudeLaw
        Maps :class:`Kinematics` to ``pf_from_body``.
    body_from_cam : Rotation
        Camera mount.
    site : SiteFrame
        Landing site / target.
    impulses : list of (t, dv_i)
        Impulsive burns (inertial delta-v [m/s]).
    events : dict
        Named times (doi, pdi, high_gate, low_gate, touchdown...).
    """

    segments: list[Segment]
    attitude: AttitudeLaw
    body_from_cam: Rotation
    site: SiteFrame
    body: Body = MOON
    impulses: list[tuple[float, NDArray[np.float64]]] = field(default_factory=list)
    events: dict[str, float] = field(default_factory=dict)

    def __post_init__(self):
        self._starts = np.array([s.t0 for s in self.segments])

    @property
    def t_start(self) -> float:
        return self.segments[0].t0

    @property
    def t_end(self) -> float:
        return self.segments[-1].t1

    @property
    def duration_s(self) -> float:
        return self.t_end - self.t_start

    def breakpoints(self) -> list[float]:
        """Times inside the span where the specific force or the velocity is discontinuous."""
        pts = {s.t0 for s in self.segments[1:]}
        for s in self.segments:
            pts.update(s.breakpoints())
        pts.update(t for t, _ in self.impulses)
        return sorted(p for p in pts if self.t_start < p < self.t_end)

    def _check(self, t: ArrayLike) -> NDArray[np.float64]:
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        eps = 1e-9 * max(1.0, abs(self.t_end))
        if t.size and (t.min() < self.t_start - eps or t.max() > self.t_end + eps):
            raise InputError(
                f"t in [{t.min()!r}, {t.max()!r}] s: expected times within the trajectory "
                f"[{self.t_start!r}, {self.t_end!r}] s"
            )
        return np.clip(t, self.t_start, self.t_end)

    def _seg_index(self, t):
        return np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self.segments) - 1)

    def translational(self, t: ArrayLike):
        """Inertial (r, v, f) (N, 3) each, plus the orbit normal (N, 3) and mass (N,)."""
        t = self._check(t)
        n = len(t)
        r, v, f, nrm = (np.zeros((n, 3)) for _ in range(4))
        m = np.full(n, np.nan)
        idx = self._seg_index(t)
        for k in np.unique(idx):
            sel = idx == k
            seg = self.segments[k]
            r[sel], v[sel], f[sel] = seg.eval(t[sel])
            nrm[sel] = seg.normal_i(t[sel])
            m[sel] = seg.mass(t[sel])
        return r, v, f, nrm, m

    def _kinematics(self, t: NDArray) -> tuple[Kinematics, tuple]:
        r_i, v_i, f_i, n_i, m = self.translational(t)
        r_pf, v_pf = inertial_to_pf(t, r_i, v_i)
        rot = rot_z(-MOON_ROTATION_RATE * t)
        f_pf = np.einsum("nij,nj->ni", rot, f_i)
        n_pf = np.einsum("nij,nj->ni", rot, n_i)
        return Kinematics(t, r_pf, v_pf, f_pf, n_pf), (r_i, v_i, m)

    def pf_from_body(self, t: ArrayLike) -> Rotation:
        t = self._check(t)
        return self.attitude(self._kinematics(t)[0])

    def inertial_from_body(self, t: ArrayLike) -> Rotation:
        t = self._check(t)
        return pf_from_inertial(t).inv() * self.pf_from_body(t)

    def angular_rate_body(self, t: ArrayLike) -> NDArray[np.float64]:
        """Inertial angular velocity in body axes (N, 3) [rad/s] (central differences)."""
        t = self._check(t)
        ta = np.maximum(t - RATE_STEP_S, self.t_start)
        tb = np.minimum(t + RATE_STEP_S, self.t_end)
        ca, cb = self.inertial_from_body(ta), self.inertial_from_body(tb)
        return (ca.inv() * cb).as_rotvec() / (tb - ta)[:, None]

    def state(self, t: ArrayLike) -> State:
        """The truth at times t (scalar or (N,)) [s]."""
        t = self._check(t)
        kin, (r_i, v_i, m) = self._kinematics(t)
        pf_from_body = self.attitude(kin)
        return State(
            t=t, position_pf=kin.r, velocity_pf=kin.v, pf_from_body=pf_from_body,
            angular_rate_body=self.angular_rate_body(t),
            specific_force_body=pf_from_body.inv().apply(kin.f),
            position_i=r_i, velocity_i=v_i, mass_kg=m,
        )

    def camera_pose(self, t: ArrayLike) -> tuple[NDArray[np.float64], Rotation]:
        """Camera position (N, 3) pf [m] and ``pf_from_cam`` (camera at the body origin)."""
        t = self._check(t)
        kin, _ = self._kinematics(t)
        return kin.r, self.attitude(kin) * self.body_from_cam

    def specific_force_i(self, t: ArrayLike) -> NDArray[np.float64]:
        return self.translational(t)[2]

    def gravity_i(self, r_i: ArrayLike) -> NDArray[np.float64]:
        """Gravity of the trajectory's model (J2 when any segment uses it) at inertial points."""
        j2 = any(s.j2 for s in self.segments)
        return gravity(r_i, body=self.body, j2=j2)


def image_times(
    images: ImageTimesConfig, trajectory: Trajectory, *, exposure_s: float = 0.0
) -> NDArray[np.float64]:
    """Shutter-open times of the images [s]: ``t_start + start_s + k / frame_rate_hz``.

    Every image (open, and close at ``+ exposure_s``, the longest exposure the camera may
    use) lies inside the trajectory.
    """
    t0 = trajectory.t_start + images.start_s
    last = trajectory.t_end - exposure_s
    dt = 1.0 / images.frame_rate_hz
    if images.count is not None:
        n = images.count
    else:
        end = last if images.duration_s is None else min(last, t0 + images.duration_s)
        n = int(math.floor((end - t0) / dt * (1 + 1e-12) + 1e-9)) + 1 if end >= t0 else 0
        if images.duration_s is not None and t0 + (n - 1) * dt >= t0 + images.duration_s - 1e-9 and n > 1:
            n -= 1  # duration is a half-open interval
    times = t0 + dt * np.arange(n)
    if n == 0 or times[-1] > last + 1e-9:
        raise ConfigError(
            f"trajectory.images: {n} images from t = {t0!r} s at {images.frame_rate_hz!r} Hz do not fit "
            f"in the trajectory [{trajectory.t_start!r}, {trajectory.t_end!r}] s: expected fewer "
            "images, a later start or a longer trajectory"
        )
    return times


# ----------------------------------------------------------------------------- builders


def _site_dir_i(site: SiteFrame, t: float) -> NDArray:
    r_i, _ = pf_to_inertial([t], site.origin_pf.reshape(1, 3))
    return r_i[0] / np.linalg.norm(r_i[0])


def _plane(motion, site: SiteFrame, t_site: float) -> tuple[float, float]:
    try:
        return plane_over_site(_site_dir_i(site, t_site), math.radians(motion.inclination_deg), motion.ascending)
    except InputError as e:
        raise ConfigError(f"trajectory.motion.inclination_deg: {e}") from None


def _circular(motion: CircularOrbitMotion, site: SiteFrame, body: Body):
    a = body.radius_m + motion.altitude_km * 1e3
    n = math.sqrt(body.gm_m3_s2 / a**3)
    if motion.raan_deg is None:
        raan, u_site = _plane(motion, site, motion.site_pass_s)
        u0 = u_site - n * motion.site_pass_s
    else:
        raan, u0 = math.radians(motion.raan_deg), math.radians(motion.arg_latitude_deg)
    r0, v0 = state_on_plane(raan, math.radians(motion.inclination_deg), u0, a, 0.0, 0.0, body)
    dur = motion.duration_s or period(a, body)
    return [coast_segment(0.0, dur, r0, v0, body=body, j2=motion.j2)], [], {}


def _descent_parts(motion, body: Body, r_apo: float, r_peri: float) -> tuple[float, float, DescentDesign]:
    sma = 0.5 * (r_apo + r_peri)
    design = design_descent(motion.guidance, motion.vehicle, vis_viva(r_peri, sma, body))
    return sma, (r_apo - r_peri) / (r_apo + r_peri), design


def _powered(t0, r_i, v_i, motion, site, body, design) -> PoweredDescentSegment:
    pdi_site = site.from_pf(inertial_to_pf([t0], r_i.reshape(1, 3))[0][0])
    downrange = -pdi_site[:2]
    phases = build_phases(design, motion.guidance, site, np.r_[downrange, 0.0], t0)
    h = np.cross(r_i, v_i)
    return PoweredDescentSegment(
        phases, r_i, v_i, motion.vehicle, normal_i=h / np.linalg.norm(h), body=body, j2=motion.j2,
        hold_s=getattr(motion, "hold_after_touchdown_s", 0.0),
    )


def _descent_events(seg: PoweredDescentSegment, events: dict) -> dict:
    ph = seg.phases
    events.update(pdi=ph[0].t_start, high_gate=ph[0].t_end, low_gate=ph[1].t_end, touchdown=ph[2].t_end)
    return events


def _descent_orbit(motion: DescentOrbitMotion | PoweredDescentMotion, site: SiteFrame, body: Body):
    r_apo = body.radius_m + motion.apoapsis_altitude_km * 1e3
    r_peri = body.radius_m + motion.periapsis_altitude_km * 1e3
    sma, ecc, design = _descent_parts(motion, body, r_apo, r_peri)
    half = 0.5 * period(sma, body)
    powered = motion.kind == "powered_descent"
    auto = motion.periapsis_uprange_km is None
    uprange = design.ground_range_m if auto else motion.periapsis_uprange_km * 1e3
    t_peri = 0.0 if powered else half
    t_site = t_peri + (design.duration_s if auto else 0.0)
    raan, u_site = _plane(motion, site, t_site)
    u_peri = u_site - uprange / np.linalg.norm(site.origin_pf)
    inc = math.radians(motion.inclination_deg)
    nu0 = 0.0 if powered else math.pi
    r0, v0 = state_on_plane(raan, inc, u_peri, sma, ecc, nu0, body)
    if powered:
        seg = _powered(0.0, r0, v0, motion, site, body, design)
        return [seg], [], _descent_events(seg, {})
    dur = motion.duration_s or half
    return [coast_segment(0.0, dur, r0, v0, body=body, j2=motion.j2)], [], {"periapsis": half}


def _mission(motion: MissionMotion, site: SiteFrame, body: Body):
    r_c = body.radius_m + motion.orbit_altitude_km * 1e3
    r_peri = body.radius_m + motion.periapsis_altitude_km * 1e3
    sma, ecc, design = _descent_parts(motion, body, r_c, r_peri)
    half = 0.5 * period(sma, body)
    t_doi, t_pdi = motion.coast_s, motion.coast_s + half
    t_site = t_pdi + (design.duration_s if motion.powered_descent else 0.0)
    uprange = design.ground_range_m if motion.powered_descent else 0.0
    raan, u_site = _plane(motion, site, t_site)
    u_peri = u_site - uprange / np.linalg.norm(site.origin_pf)
    inc = math.radians(motion.inclination_deg)
    n_c = math.sqrt(body.gm_m3_s2 / r_c**3)
    u0 = u_peri - math.pi - n_c * t_doi
    r0, v0 = state_on_plane(raan, inc, u0, r_c, 0.0, 0.0, body)
    segs: list[Segment] = []
    if t_doi > 0:
        segs.append(coast_segment(0.0, t_doi, r0, v0, body=body, j2=motion.j2))
        r1, v1, _ = segs[-1].eval([t_doi])
        r1, v1 = r1[0], v1[0]
    else:
        r1, v1 = r0, v0
    v_apo = vis_viva(r_c, sma, body)
    dv = v1 / np.linalg.norm(v1) * v_apo - v1
    log.info("DOI at t = %.1f s: delta-v %.2f m/s (circular %.1f -> %.1f m/s)", t_doi,
             np.linalg.norm(dv), circular_speed(r_c, body), v_apo)
    segs.append(coast_segment(t_doi, t_pdi, r1, v1 + dv, body=body, j2=motion.j2))
    events = {"doi": t_doi, "periapsis": t_pdi}
    if motion.powered_descent:
        r2, v2, _ = segs[-1].eval([t_pdi])
        seg = _powered(t_pdi, r2[0], v2[0], motion, site, body, design)
        segs.append(seg)
        _descent_events(seg, events)
    return segs, [(t_doi, dv)], events


def _attitude_law(config: AttitudeConfig, motion, site: SiteFrame, imported) -> AttitudeLaw:
    cam_from_body = body_from_cam_mount(config).inv()
    kind = config.kind
    if kind == "auto":
        kind = "file" if imported is not None else "target"
    if kind == "nadir":
        return nadir_law(cam_from_body, math.radians(config.off_nadir_deg))
    if kind == "target":
        return target_law(cam_from_body, site.origin_pf)
    if kind == "thrust":
        return thrust_law(cam_from_body)
    if kind == "user":
        if config.table is not None:
            tab = np.asarray(config.table, dtype=np.float64)
            return table_law(tab[:, 0], _quat(tab[:, 1:], "trajectory.attitude.table"), config.frame)
        q = _quat(np.asarray([config.quaternion_xyzw]), "trajectory.attitude.quaternion_xyzw")
        return table_law(np.array([0.0]), q, config.frame)
    if imported is None:
        raise ConfigError(
            f"trajectory.attitude.kind = 'file' with motion kind {motion.kind!r}: expected an "
            "imported trajectory (csv, pangu_flight) or another attitude kind"
        )
    return table_law(imported.t, imported.pf_from_body, "pf")


def _quat(q: NDArray, name: str) -> Rotation:
    n = np.linalg.norm(q, axis=1)
    if not np.all(n > 0):
        raise ConfigError(f"{name}: expected non-zero quaternions (x, y, z, w)")
    return Rotation.from_quat(q / n[:, None])


def build_trajectory(
    config: TrajectoryConfig, *, body: Body = MOON, site_lat_deg: float | None = None,
    site_lon_deg: float | None = None, site_height_m: float = 0.0,
    base_dir: str | Path | None = None,
) -> Trajectory:
    """Build the truth trajectory a ``trajectory`` section describes.

    Parameters
    ----------
    config : TrajectoryConfig
    body : Body
    site_lat_deg, site_lon_deg : float, optional
        Site used when the section gives none (the terrain site); default (0, 0).
    site_height_m : float
        Height of the touchdown point above the reference sphere (e.g. the terrain height at
        the site); the descent lands there.
    base_dir : path, optional
        Directory relative file names (csv, pangu_flight) are resolved against.
    """
    lat = config.site_lat_deg if config.site_lat_deg is not None else (site_lat_deg or 0.0)
    lon = config.site_lon_deg if config.site_lon_deg is not None else (site_lon_deg or 0.0)
    site = SiteFrame.at_latlon(math.radians(lat), math.radians(lon), site_height_m, body=body)
    motion = config.motion
    imported = None
    if isinstance(motion, CircularOrbitMotion):
        segs, imp, ev = _circular(motion, site, body)
    elif isinstance(motion, MissionMotion):
        segs, imp, ev = _mission(motion, site, body)
    elif isinstance(motion, DescentOrbitMotion):
        segs, imp, ev = _descent_orbit(motion, site, body)
    elif isinstance(motion, CsvMotion | PanguFlightMotion):
        from .trajio import load_imported

        imported = load_imported(
            motion, site, base_dir=base_dir, body_from_cam=body_from_cam_mount(config.attitude)
        )
        segs, imp, ev = [SplineSegment(imported.t, imported.position_pf, body=body)], [], {}
    else:  # pragma: no cover
        raise ConfigError(f"trajectory.motion.kind = {motion.kind!r}: not supported")
    law = _attitude_law(config.attitude, motion, site, imported)
    return Trajectory(segs, law, body_from_cam_mount(config.attitude), site, body, imp, ev)


def trajectory_from_scenario(scenario, *, base_dir: str | Path | None = None, site_height_m: float = 0.0) -> Trajectory:
    """:func:`build_trajectory` for a :class:`lunarsim.config.Scenario` (site from the terrain
    section unless the trajectory gives one; body from the body section)."""
    terrain = getattr(scenario, "terrain", None)
    body_cfg = getattr(scenario, "body", None)
    body = body_cfg.body() if body_cfg is not None else MOON
    return build_trajectory(
        scenario.trajectory, body=body,
        site_lat_deg=getattr(terrain, "site_lat_deg", None),
        site_lon_deg=getattr(terrain, "site_lon_deg", None),
        site_height_m=site_height_m, base_dir=base_dir,
    )


# ----------------------------------------------------------------------------- imported


class SplineSegment(Segment):
    """Positions sampled in pf, interpolated by a cubic spline (C2): velocity and acceleration
    by differentiation; specific force = inertial acceleration - point-mass gravity."""

    def __init__(self, t: ArrayLike, position_pf: ArrayLike, *, body: Body = MOON):
        t = np.asarray(t, dtype=np.float64)
        super().__init__(t0=float(t[0]), t1=float(t[-1]), body=body, j2=False)
        self._spl = CubicSpline(t, np.asarray(position_pf, dtype=np.float64), axis=0)

    def eval_pf(self, t):
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), self.t0, self.t1)
        return self._spl(t), self._spl(t, 1), self._spl(t, 2)

    def eval(self, t):
        t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), self.t0, self.t1)
        r, v, a = self.eval_pf(t)
        a_abs = a + 2.0 * np.cross(OMEGA_VEC, v) + np.cross(OMEGA_VEC, np.cross(OMEGA_VEC, r))
        r_i, v_i = pf_to_inertial(t, r, v)
        rot = rot_z(MOON_ROTATION_RATE * t)
        f_i = np.einsum("nij,nj->ni", rot, a_abs) - gravity(r_i, body=self.body)
        return r_i, v_i, f_i

    def normal_i(self, t):
        r, v, _ = self.eval(t)
        h = np.cross(r, v)
        hn = np.linalg.norm(h, axis=1, keepdims=True)
        fallback = np.cross(r, np.array([0.0, 0.0, 1.0]))
        h = np.where(hn > 1e-3, h, fallback)
        return _unit(h)
