"""Synthetic inputs of the navigation-filter tests and benchmark: a powered descent, its IMU,
and simple measurements drawn from the truth (star tracker, altimeter on the reference
sphere, crater lines of sight, position fixes, tracked terrain features).

The terrain is the reference sphere throughout, so the filter's ray caster is exact.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from lunarsim.datasets.config import ImuConfig, TrajectoryConfig
from lunarsim.datasets.navsensors import Imu, sphere_raycaster
from lunarsim.datasets.orbits import inertial_to_pf, pf_to_inertial
from lunarsim.datasets.trajectory import build_trajectory
from lunarsim.frames import MOON
from lunarsim.nav.ekf import InitialState
from lunarsim.nav.imu_propagation import quat_from_rotvec, quat_mul
from lunarsim.nav.measurements import (
    AltimeterMeasurement,
    CameraModel,
    CraterLosMeasurement,
    FeatureMeasurement,
    ImuBlock,
    PositionFixMeasurement,
    StarTrackerMeasurement,
)

QUIET = dict(
    gyro_bias_deg_h=0, gyro_bias_instability_deg_h=0, gyro_arw_deg_sqrt_h=0, gyro_scale_factor_ppm=0,
    gyro_misalignment_urad=0, accel_bias_ug=0, accel_bias_instability_ug=0, accel_vrw_m_s_sqrt_h=0,
    accel_scale_factor_ppm=0, accel_misalignment_urad=0,
)
#: the modelled IMU errors only (no scale factor / misalignment): the filter's own model
MODELLED = dict(gyro_scale_factor_ppm=0, gyro_misalignment_urad=0, accel_scale_factor_ppm=0, accel_misalignment_urad=0)
SPHERE = sphere_raycaster(MOON.radius_m)


def descent():
    cfg = TrajectoryConfig.model_validate({
        "site_lat_deg": 10.0, "site_lon_deg": 20.0,
        "motion": {"kind": "powered_descent"}, "attitude": {"kind": "thrust", "camera_tilt_deg": 45.0}})
    return build_trajectory(cfg)


def camera(traj) -> CameraModel:
    return CameraModel(700.0, 700.0, 511.5, 511.5, 1024, 1024, traj.body_from_cam)


def imu_block(traj, imu_config: ImuConfig, t0: float, t1: float, *, seed: int, truth: bool = False):
    s = Imu(imu_config, seed=seed).measure(traj, t0, t1)
    return ImuBlock(s.t, s.gyro_truth if truth else s.gyro, s.accel_truth if truth else s.accel, s.output)


def initial_cov(imu_config: ImuConfig, *, att=1e-3, pos=100.0, vel=0.5) -> np.ndarray:
    sig = np.r_[[att] * 3, [pos] * 3, [vel] * 3, [max(imu_config.gyro_bias, 1e-9)] * 3,
                [max(imu_config.accel_bias, 1e-9)] * 3]
    return np.diag(sig**2)


def true_init(traj, t0: float, cov: np.ndarray) -> InitialState:
    st = traj.state(t0)
    return InitialState(t0, st.inertial_from_body[0].as_quat(), st.position_i[0], st.velocity_i[0],
                        np.zeros(3), np.zeros(3), cov)


def dispersed_init(traj, t0: float, cov: np.ndarray, rng) -> tuple[InitialState, np.ndarray]:
    """Initial estimate = truth - e with e ~ N(0, cov) (biases: the IMU's turn-on biases are
    drawn by the IMU itself; the estimate starts at 0 so its error is the IMU's bias)."""
    st = traj.state(t0)
    e = rng.multivariate_normal(np.zeros(15), cov)
    q = quat_mul(st.inertial_from_body[0].as_quat(), quat_from_rotvec(-e[0:3]))
    init = InitialState(t0, q, st.position_i[0] - e[3:6], st.velocity_i[0] - e[6:9], np.zeros(3), np.zeros(3), cov)
    return init, e


def measurements(traj, cam: CameraModel, t0: float, t1: float, rng, *, star_hz=5.0, alt_hz=10.0, img_hz=1.0,
                 star_sigma=5e-5, alt_sigma_rel=0.002, px_sigma=0.5, map_sigma=5.0, n_craters=12,
                 fix=False, features=0, feature_px=0.3, delay_s=0.0):
    """Measurement records over (t0, t1] drawn from the truth."""
    out = []
    ts = np.arange(t0 + 1.0 / star_hz, t1 + 1e-9, 1.0 / star_hz) if star_hz else np.zeros(0)
    if len(ts):
        qs = traj.inertial_from_body(ts).as_quat()
        for t, q in zip(ts, qs, strict=True):
            out.append(StarTrackerMeasurement(float(t), quat_mul(q, quat_from_rotvec(rng.normal(0, star_sigma, 3))),
                                              np.eye(3) * star_sigma**2))
    b = cam.body_from_cam.apply([0.0, 0.0, 1.0])  # altimeter along the camera boresight
    ts = np.arange(t0 + 1.0 / alt_hz, t1 + 1e-9, 1.0 / alt_hz) if alt_hz else np.zeros(0)
    if len(ts):
        st = traj.state(ts)
        rho = SPHERE(st.position_pf, st.pf_from_body.apply(b))
        for t, r in zip(ts, rho, strict=True):
            sig = alt_sigma_rel * r
            out.append(AltimeterMeasurement(float(t), r + rng.normal(0, sig), sig, b))
    tracks: dict = {}
    next_id = 0
    ts = np.arange(t0 + 1.0 / img_hz, t1 + 1e-9, 1.0 / img_hz) if img_hz else np.zeros(0)
    states = traj.state(ts) if len(ts) else None
    for i, t in enumerate(ts):
        st = _pick(states, i)
        pf_from_cam = st.pf_from_body * cam.body_from_cam
        ta = float(t) + delay_s
        if n_craters:
            uv = np.c_[rng.uniform(40, cam.width_px - 40, n_craters), rng.uniform(40, cam.height_px - 40, n_craters)]
            x_pf = _cast(st.position_pf[0], pf_from_cam, uv, cam)
            uvm = uv + rng.normal(0, px_sigma, uv.shape)
            ok = np.isfinite(x_pf).all(axis=1)
            out.append(CraterLosMeasurement(
                float(t), uvm[ok], np.full(ok.sum(), px_sigma), x_pf[ok] + rng.normal(0, map_sigma, x_pf[ok].shape),
                np.full(ok.sum(), map_sigma), i * n_craters + np.arange(ok.sum()), t_available=ta))
        if fix:
            sig = 20.0
            out.append(PositionFixMeasurement(float(t), st.position_pf[0] + rng.normal(0, sig, 3), np.eye(3) * sig**2,
                                              t_available=ta))
        if features:
            # keep the tracks still in view, top up to `features` with new points
            alive = {}
            for k, x in tracks.items():
                uv = _project(st.position_pf[0], pf_from_cam, x[None], cam)[0]
                if np.all(np.isfinite(uv)) and 0 <= uv[0] < cam.width_px and 0 <= uv[1] < cam.height_px and rng.random() > 0.1:
                    alive[k] = x
            while len(alive) < features:
                uv = np.array([[rng.uniform(40, cam.width_px - 40), rng.uniform(40, cam.height_px - 40)]])
                x = _cast(st.position_pf[0], pf_from_cam, uv, cam)[0]
                if np.all(np.isfinite(x)):
                    alive[next_id] = x
                    next_id += 1
            tracks = alive
            ids = np.array(sorted(tracks), dtype=np.int64)
            pts = np.array([tracks[k] for k in ids])
            uv = _project(st.position_pf[0], pf_from_cam, pts, cam) + rng.normal(0, feature_px, (len(ids), 2))
            out.append(FeatureMeasurement(float(t), ids, uv, feature_px, t_available=ta))
    return out


def _pick(states, i):
    class _S:
        position_pf = states.position_pf[i:i + 1]
        pf_from_body = states.pf_from_body[i]
    return _S


def _cast(p_pf, pf_from_cam: Rotation, uv, cam):
    x_cam = np.c_[(uv[:, 0] - cam.cx) / cam.fx, (uv[:, 1] - cam.cy) / cam.fy, np.ones(len(uv))]
    d = pf_from_cam.apply(x_cam)
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    rho = SPHERE(np.repeat(p_pf[None], len(uv), 0), d)
    return p_pf + rho[:, None] * d


def _project(p_pf, pf_from_cam: Rotation, x_pf, cam):
    xc = pf_from_cam.inv().apply(x_pf - p_pf)
    z = np.where(xc[:, 2] > 0, xc[:, 2], np.nan)
    return np.c_[cam.fx * xc[:, 0] / z + cam.cx, cam.fy * xc[:, 1] / z + cam.cy]


def errors(traj, res) -> np.ndarray:
    """Error state (M, 15) truth - estimate at the result's times (attitude: right perturbation)."""
    tr = traj.state(res.t)
    e = np.zeros((len(res.t), 15))
    e[:, 0:3] = (Rotation.from_quat(res.q_inertial_from_body).inv() * tr.inertial_from_body).as_rotvec()
    e[:, 3:6] = tr.position_i - res.position_i
    e[:, 6:9] = tr.velocity_i - res.velocity_i
    return e


__all__ = ["descent", "camera", "imu_block", "measurements", "true_init", "dispersed_init", "errors",
           "inertial_to_pf", "pf_to_inertial"]
