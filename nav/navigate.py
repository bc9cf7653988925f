"""Closed-loop navigation on a rendered dataset: detection, matching and tracking feed the
filter frame by frame (issue 13 item 3b, ``lunarsim navigate DATASET -o DIR``).

What runs, in time order over the dataset's span:

* the IMU table drives the error-state EKF (:mod:`lunarsim.nav.ekf`); star-tracker and
  altimeter rows are applied as they come (``valid`` rows only);
* at each image's mid-exposure time the filter's *own* predicted pose (propagated state) and
  covariance are what the image processing gets: the baseline crater detector, the matcher
  (search region from the predicted position/attitude sigma, ``nav.matching``), and the KLT
  tracker (epipolar search from the predicted relative pose). Their outputs become
  measurement records (:mod:`lunarsim.nav.measurements`): crater lines of sight (tight: the
  matched detections' centres, corrected for the predicted perspective offset of the rim
  ellipse centre, against the catalog point a centre images, ``centre_depth_fraction``) or
  the matcher's position fix (loose), and the tracked features;
* ``latency_s`` delays the image measurements (applied at their capture time by the filter's
  back-propagation).

The initial estimate is the truth at the first IMU sample perturbed by the matcher's prior
(``nav.matching.pose_error_m`` / ``attitude_error_deg``, seeded from the scenario seed) and the
IMU turn-on bias sigmas, with that covariance. The filter's terrain model is the sphere
through the site (``|patch_origin_pf|``) unless the caller passes a raycaster.

Errors are reported against the dataset's ``truth`` table (interpolated: positions and
velocities by cubic splines, attitude by Slerp): position and velocity errors in the site ENU
frame of the first frame, attitude as the 3-dof body rotation error, NEES per block.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import time
from pathlib import Path
from typing import Any

import numpy as np
from scipy.spatial.transform import Rotation

from lunarsim.errors import InputError

log = logging.getLogger(__name__)

__all__ = ["navigate_dataset", "write_navigation"]


def _cols(table, prefix: str, axes: str = "xyz") -> np.ndarray:
    return np.column_stack([np.asarray(table[f"{prefix}_{a}"], dtype=np.float64) for a in axes])


def _need(ds, name: str):
    if name not in ds.table_names:
        raise InputError(f"{ds.path}: no tables/{name} table: closed-loop navigation needs the IMU, "
                         f"truth and poses tables (tables present: {', '.join(ds.table_names) or 'none'})")
    return ds.table(name)


class _Truth:
    """The dataset's truth table as functions of time (pf and inertial)."""

    def __init__(self, table, source: str):
        from scipy.interpolate import CubicSpline
        from scipy.spatial.transform import Slerp

        try:
            t = np.asarray(table["t"], dtype=np.float64)
            r = _cols(table, "position_pf_m")
            v = _cols(table, "velocity_pf_m_s")
            q = _cols(table, "q_pf_from_body", "xyzw")
        except KeyError as e:
            raise InputError(f"{source}: column {e.args[0]} missing from tables/truth") from None
        if len(t) < 4 or np.any(np.diff(t) <= 0):
            raise InputError(f"{source}: tables/truth needs >= 4 rows with increasing t")
        self.t0, self.t1 = float(t[0]), float(t[-1])
        self._r, self._v = CubicSpline(t, r), CubicSpline(t, v)
        self._q = Slerp(t, Rotation.from_quat(q))

    def at(self, t):
        from lunarsim.datasets.orbits import pf_from_inertial, pf_to_inertial

        t = np.clip(np.atleast_1d(np.asarray(t, dtype=np.float64)), self.t0, self.t1)
        r_pf, v_pf = self._r(t), self._v(t)
        r_i, v_i = pf_to_inertial(t, r_pf, v_pf)
        i_from_body = pf_from_inertial(t).inv() * self._q(t)
        return dict(t=t, position_pf=r_pf, velocity_pf=v_pf, position_i=r_i, velocity_i=v_i,
                    inertial_from_body=i_from_body)


def _imu_block(table, output: str):
    from .measurements import ImuBlock

    g, a = ("dtheta", "dv") if output == "increments" else ("omega", "f")
    try:
        return ImuBlock(np.asarray(table["t"], dtype=np.float64), _cols(table, g), _cols(table, a), output)
    except KeyError as e:
        raise InputError(f"tables/imu: column {e.args[0]} missing (IMU output {output!r})") from None


def _sensor_measurements(ds, scenario) -> list:
    """Star tracker and altimeter records from the dataset tables (valid rows)."""
    from lunarsim.datasets.navsensors import _frame_from_boresight

    from .measurements import AltimeterMeasurement, StarTrackerMeasurement

    sens = scenario.trajectory.sensors
    out: list = []
    if sens.star_tracker.enabled and "star_tracker" in ds.table_names:
        st = ds.table("star_tracker")
        c = sens.star_tracker
        s_xy, s_z = math.radians(c.sigma_arcsec / 3600.0), math.radians(c.roll_sigma_arcsec / 3600.0)
        m = _frame_from_boresight(c.boresight_body).as_matrix()
        cov_body = m @ np.diag([s_xy**2, s_xy**2, s_z**2]) @ m.T
        q = _cols(st, "q_inertial_from_body", "xyzw")
        for t, ok, qi in zip(np.asarray(st["t"], float), np.asarray(st["valid"]), q, strict=True):
            if ok and np.all(np.isfinite(qi)):
                out.append(StarTrackerMeasurement(float(t), qi, cov_body))
    if sens.altimeter.enabled and "altimeter" in ds.table_names:
        al = ds.table("altimeter")
        c = sens.altimeter
        b = np.asarray(c.boresight_body, float)
        b = b / np.linalg.norm(b)
        for t, ok, rg in zip(np.asarray(al["t"], float), np.asarray(al["valid"]), np.asarray(al["range_m"], float), strict=True):
            if ok and np.isfinite(rg) and c.sigma_percent > 0:
                out.append(AltimeterMeasurement(float(t), float(rg), float(rg * c.sigma_percent / 100.0), b))
    return out


def _camera_model(camera, attitude_cfg):
    from lunarsim.datasets.trajectory import body_from_cam_mount

    from .measurements import CameraModel

    return CameraModel(camera.fx, camera.fy, camera.cx, camera.cy, camera.width, camera.height,
                       body_from_cam_mount(attitude_cfg))


def _initial_state(truth: _Truth, t0: float, scenario, rng: np.random.Generator, pos_sigma_m: float, att_sigma_rad: float,
                   vel_sigma_m_s: float):
    from .ekf import InitialState

    tr = truth.at(t0)
    imu = scenario.trajectory.sensors.imu
    sig = np.r_[[att_sigma_rad] * 3, [pos_sigma_m] * 3, [vel_sigma_m_s] * 3, [imu.gyro_bias] * 3, [imu.accel_bias] * 3]
    sig = np.maximum(sig, 1e-12)
    e = rng.standard_normal(15) * sig
    q = (tr["inertial_from_body"][0] * Rotation.from_rotvec(-e[:3])).as_quat()  # true = est * exp(e)
    return InitialState(t0, q, tr["position_i"][0] - e[3:6], tr["velocity_i"][0] - e[6:9], np.zeros(3), np.zeros(3),
                        np.diag(sig**2))


def _est_pose(state, camera_model, site):
    """Camera pose (site frame) of the filter's current estimate."""
    from lunarsim.datasets.orbits import pf_from_inertial
    from lunarsim.render.camera import Pose

    pf_from_i = pf_from_inertial(state.t)[0]
    pf_from_body = pf_from_i * Rotation.from_quat(state.q)
    return Pose.from_pf(site, pf_from_body * camera_model.body_from_cam, pf_from_i.apply(state.p))


def navigate_dataset(path: str | Path, *, config=None, crater: bool = True, relative: bool = True,
                     star_tracker: bool = True, altimeter: bool = True, latency_s: float = 0.0,
                     max_frames: int | None = None, raycast=None,
                     init_velocity_sigma_m_s: float = 0.5, filter_config=None, max_craters: int = 40,
                     feature_sigma_px: float = 0.3) -> dict[str, Any]:
    """Run detection, matching, tracking and the filter over a dataset in closed loop.

    Parameters
    ----------
    path : dataset directory
    config : NavConfig, optional
        Default: the dataset's own scenario ``nav`` section (``nav.filter``, ``nav.matching``,
        ``nav.detector``, ``nav.tracker``).
    crater, relative, star_tracker, altimeter : bool
        Sensor suite (the IMU always runs).
    latency_s : float
        Image-processing latency: image measurements are available this long after capture.
    max_frames : int, optional
    raycast : callable, optional
        The filter's terrain model (default: the sphere through the site).
    init_velocity_sigma_m_s : float
        Initial velocity error 1-sigma per axis (position and attitude: the matcher's prior).
    filter_config : FilterConfig, optional
        Replaces ``config.filter`` (fusion-strategy comparisons).
    max_craters : int
        Tight mode: at most this many matched craters per image enter the update (evenly
        spread over the matched sizes).
    feature_sigma_px : float
        Pixel noise of the tracked features (the baseline tracker's RMS error on the demo is
        0.25 px, ``lunarsim track``).

    Returns
    -------
    dict with ``series`` (per output time), ``frames`` (per image: counts, stage times),
    ``updates`` (the filter's log), ``summary``.
    """
    import lunarsim.datasets as lds
    from lunarsim.datasets.navsensors import sphere_raycaster
    from lunarsim.frames import MOON
    from lunarsim.render.camera import Camera
    from lunarsim.rng import rng_for

    from .centre_errors import split_centre_noise
    from .detector import BaselineDetector
    from .ekf import NavigationFilter
    from .evaluate import _CatalogPf, frame_meta, frame_truth, local_vertical_from_pose
    from .matching import _pinhole_predictions, centre_points, match_craters
    from .measurements import CraterLosMeasurement, FeatureMeasurement, PositionFixMeasurement
    from .tracking import KltTracker, MotionPrediction

    if not (math.isfinite(latency_s) and latency_s >= 0):
        raise InputError(f"--latency-s = {latency_s!r}: expected a finite delay >= 0 [s]")
    ds = lds.open(path)
    sc = ds.scenario
    cfg = config if config is not None else sc.nav
    fcfg = cfg.filter
    if filter_config is not None:
        fcfg = filter_config
    if latency_s > fcfg.max_delay_s:
        raise InputError(f"--latency-s = {latency_s}: above nav.filter.max_delay_s = {fcfg.max_delay_s} s "
                         "(the filter keeps no older history)")
    imu_cfg = sc.trajectory.sensors.imu
    if not imu_cfg.enabled:
        raise InputError(f"{ds.path}: the scenario's IMU is disabled (trajectory.sensors.imu.enabled): "
                         "the filter propagates with it")
    imu = _imu_block(_need(ds, "imu"), imu_cfg.output)
    truth = _Truth(_need(ds, "truth"), str(ds.path))
    frames = ds[: (len(ds) if max_frames is None else min(len(ds), max_frames))]
    if not frames:
        raise InputError(f"{ds.path}: no frames to navigate on")
    camera = Camera.from_config(sc.camera)
    cam_model = _camera_model(camera, sc.trajectory.attitude)
    site0, _ = frame_truth(frames[0].record)
    if raycast is None:
        raycast = sphere_raycaster(float(np.linalg.norm(site0.origin_pf)))
    sensors = _sensor_measurements(ds, sc)
    sensors = [m for m in sensors if (star_tracker or type(m).__name__ != "StarTrackerMeasurement")
               and (altimeter or type(m).__name__ != "AltimeterMeasurement")]
    t0 = float(imu.t[0])
    t_mid = np.array([float(f.record["t_s"]) + 0.5 * float(f.record.get("exposure_s", 0.0)) for f in frames])
    t_end = min(float(imu.t[-1]), truth.t1)
    if max_frames is not None and len(frames) < len(ds):  # stop with the last image taken
        t_end = min(t_end, float(t_mid[-1]) + (float(np.median(np.diff(t_mid))) if len(t_mid) > 1 else 0.0))
    sensors = [m for m in sensors if t0 < m.t <= t_end]
    pe, ae = cfg.matching.pose_error_m, math.radians(cfg.matching.attitude_error_deg)
    init = _initial_state(truth, t0, sc, rng_for(sc.seed, "nav.filter", 0), pe, ae, init_velocity_sigma_m_s)
    filt = NavigationFilter(init, imu, fcfg, imu_cfg, cam_model, raycast, None, bool(getattr(sc.trajectory.motion, "j2", False)),
                   MOON, None)
    if latency_s > 0:
        filt.enable_history()
    detector = BaselineDetector(cfg.detector)
    catalog = _CatalogPf(ds.crater_catalog(), sc.render.label_min_depth_to_diameter) if crater else None
    tracker = KltTracker(cfg.tracker) if relative else None
    events = [(m.t, 0, i) for i, m in enumerate(sensors)] + [(t, 1, k) for k, t in enumerate(t_mid) if t0 < t <= t_end]
    events.sort()
    pending: list[tuple[float, int, Any]] = []  # (t_available, seq, record)
    frame_rows: list[dict[str, Any]] = []
    prev_pose = None
    seq = len(sensors)

    def flush(now: float):
        nonlocal pending
        due = sorted(p for p in pending if p[0] <= now + 1e-9)
        pending = [p for p in pending if p[0] > now + 1e-9]
        for _, s, m in due:
            filt.advance(now)
            filt.process_delayed(m, s)

    for t, kind, i in events:
        flush(t)
        filt.advance(t)
        if kind == 0:
            filt.process(sensors[i], i)
            filt.prune()
            continue
        frame = frames[i]
        site, true_pose = frame_truth(frame.record)
        pose = _est_pose(filt.state, cam_model, site)
        cov = filt.state.cov
        row: dict[str, Any] = {"frame": frame.index, "t_s": t}
        img = frame.image
        recs = []
        if crater:
            t1 = time.perf_counter()
            # the local vertical (oblique rectification) from the estimated attitude and position
            meta = dataclasses.replace(frame_meta(frame.record, sc), up_cam=tuple(local_vertical_from_pose(
                pose.pf_from_cam(site), pose.position_pf(site), float(np.linalg.norm(site.origin_pf)))))
            dets = detector.detect(img, meta)
            t2 = time.perf_counter()
            p_sig = float(math.sqrt(max(np.linalg.eigvalsh(cov[3:6, 3:6]).max(), 0.0)))
            a_sig = float(math.sqrt(max(np.linalg.eigvalsh(cov[0:3, 0:3]).max(), 0.0)))
            geom = catalog.in_site(site)
            res = match_craters(dets, geom, camera, pose, position_sigma_m=p_sig, attitude_sigma_rad=a_sig,
                                config=cfg.matching, rng=rng_for(sc.seed, "nav.match", int(frame.index)))
            t3 = time.perf_counter()
            row.update(detections=len(dets), matches=int(res.n_matches), fix=res.quality or "none",
                       detect_ms=1e3 * (t2 - t1), match_ms=1e3 * (t3 - t2))
            if res.success and fcfg.crater_mode == "loose" and res.quality == "good":
                c3 = np.asarray(res.covariance)[:3, :3]
                r_pf = site.pf_from_site.as_matrix()
                recs.append(PositionFixMeasurement(t, site.to_pf(res.position_site), r_pf @ c3 @ r_pf.T, t + latency_s))
            elif res.success and fcfg.crater_mode == "tight":
                di, ki = res.det_index, res.catalog_index
                if len(di) > max_craters:  # a bounded update: an even spread over the sizes
                    order = np.argsort(dets.radius_px[di], kind="stable")
                    keep = np.sort(order[np.linspace(0, len(di) - 1, max_craters).round().astype(int)])
                    di, ki = di[keep], ki[keep]
                sub = geom.subset(ki)
                ell, ctr, r_px, range_m, _ = _pinhole_predictions(sub, camera, pose)
                det_px = camera.undistort(np.column_stack([dets.u_px[di], dets.v_px[di]]), check=False)
                uv = det_px - (ell - ctr)
                pts = site.to_pf(centre_points(sub, cfg.matching.centre_depth_fraction))
                # white pixel noise + the crater-specific persistent part as landmark error
                # (counted once per crater by the filter's repeated map-tie rule)
                r_px = np.where(np.isfinite(r_px), r_px, np.asarray(dets.radius_px[di], float))
                sig, lm_sig = split_centre_noise(
                    max(float(res.sigma_px), cfg.matching.centre_sigma_px), np.sqrt(sub.a_m * sub.b_m), r_px,
                    persistent_fraction=cfg.matching.centre_persistent_fraction,
                    floor_px=cfg.matching.centre_sigma_px, catalog_sigma_m=cfg.matching.catalog_sigma_m,
                    persistent_px=cfg.matching.centre_persistent_px, metres_per_px=range_m / camera.fx)
                recs.append(CraterLosMeasurement(t, uv, sig, pts, lm_sig,
                                                 np.asarray(geom.ids)[ki].astype(np.int64), t + latency_s))
        if relative:
            pred = None
            if prev_pose is not None:
                pred = MotionPrediction(camera, prev_pose, pose, plane_point_site=np.zeros(3))
            t1 = time.perf_counter()
            tracks = tracker.step(img, t, prediction=pred)
            row.update(tracks=len(tracks), track_ms=1e3 * (time.perf_counter() - t1))
            if len(tracks):
                uv = camera.undistort(np.asarray(tracks.uv_px, float), check=False)
                recs.append(FeatureMeasurement(t, np.asarray(tracks.track_id, np.int64), uv, feature_sigma_px,
                                               t + latency_s))
        t1 = time.perf_counter()
        for m in recs:
            seq += 1
            if latency_s > 0:
                pending.append((m.t_available, seq, m))
            else:
                filt.process(m, seq)
        filt.prune()
        row["filter_ms"] = 1e3 * (time.perf_counter() - t1)
        prev_pose = _est_pose(filt.state, cam_model, site)  # after this image's updates
        p_true = true_pose.position_pf(site)
        row["position_error_m"] = float(np.linalg.norm(pose.position_pf(site) - p_true))
        frame_rows.append(row)
        log.info("frame %d: %s", frame.index, {k: (round(v, 3) if isinstance(v, float) else v) for k, v in row.items()})
    flush(t_end)
    filt.advance(t_end)
    res = filt.result()
    return _assemble(res, truth, site0, frame_rows, str(ds.path), dict(crater=crater, relative=relative,
                     star_tracker=star_tracker, altimeter=altimeter, latency_s=latency_s,
                     crater_mode=fcfg.crater_mode, relative_mode=fcfg.relative_mode))


def _assemble(res, truth: _Truth, site, frame_rows, dataset: str, suite: dict) -> dict[str, Any]:
    from scipy.stats import chi2

    from lunarsim.datasets.orbits import pf_from_inertial

    ok = np.all(np.isfinite(res.position_i), axis=1)
    t = res.t[ok]
    tr = truth.at(t)
    pf = pf_from_inertial(t)
    e_p_i = tr["position_i"] - res.position_i[ok]
    e_v_i = tr["velocity_i"] - res.velocity_i[ok]
    q_est = Rotation.from_quat(res.q_inertial_from_body[ok])
    e_th = (q_est.inv() * tr["inertial_from_body"]).as_rotvec()  # true = est * exp(e)
    r_site = site.pf_from_site.inv()
    e_p = r_site.apply(pf.apply(e_p_i))
    e_v = r_site.apply(pf.apply(e_v_i))
    cov = res.cov[ok]
    # covariance of position/velocity in the site frame
    m = (r_site * pf).as_matrix()
    cp = np.einsum("nij,njk,nlk->nil", m, cov[:, 3:6, 3:6], m)
    cv = np.einsum("nij,njk,nlk->nil", m, cov[:, 6:9, 6:9], m)
    ca = cov[:, 0:3, 0:3]

    def nees(e, c):
        return np.einsum("ni,ni->n", e, np.linalg.solve(c, e[:, :, None])[:, :, 0])

    n_p, n_v, n_a = nees(e_p, cp), nees(e_v, cv), nees(e_th, ca)
    lo, hi = chi2.ppf(0.025, 3), chi2.ppf(0.975, 3)
    series = {"t_s": t}
    for name, e, c in (("position", e_p, cp), ("velocity", e_v, cv), ("attitude", e_th, ca)):
        unit = {"position": "m", "velocity": "m_s", "attitude": "rad"}[name]
        for j, ax in enumerate(("e", "n", "u") if name != "attitude" else ("x", "y", "z")):
            series[f"{name}_error_{ax}_{unit}"] = e[:, j]
            series[f"{name}_sigma_{ax}_{unit}"] = np.sqrt(np.maximum(c[:, j, j], 0.0))
    series.update(nees_position=n_p, nees_velocity=n_v, nees_attitude=n_a)
    est_pf = pf.apply(res.position_i[ok])
    q_pf = (pf * q_est).as_quat()
    summary = {
        "dataset": dataset, "suite": suite, "frames": len(frame_rows),
        "final_position_error_m": float(np.linalg.norm(e_p[-1])) if len(t) else math.nan,
        "final_velocity_error_m_s": float(np.linalg.norm(e_v[-1])) if len(t) else math.nan,
        "final_attitude_error_deg": float(np.degrees(np.linalg.norm(e_th[-1]))) if len(t) else math.nan,
        "rmse_position_m": float(np.sqrt(np.mean(np.sum(e_p**2, 1)))),
        "rmse_velocity_m_s": float(np.sqrt(np.mean(np.sum(e_v**2, 1)))),
        "rmse_attitude_deg": float(np.degrees(np.sqrt(np.mean(np.sum(e_th**2, 1))))),
        "nees_bounds_95": [float(lo), float(hi)],
        "nees_inside_fraction": {k: float(np.mean((v >= lo) & (v <= hi))) for k, v in
                                 (("position", n_p), ("velocity", n_v), ("attitude", n_a))},
        "nees_mean": {"position": float(np.mean(n_p)), "velocity": float(np.mean(n_v)),
                      "attitude": float(np.mean(n_a))},
    }
    kinds = sorted({u["kind"] for u in res.updates})
    summary["updates"] = {k: {"n": sum(u["kind"] == k for u in res.updates),
                              "accepted": sum(u["kind"] == k and u["accepted"] for u in res.updates),
                              "mean_nis_per_dof": float(np.nanmean([u["nis"] / u["dof"] for u in res.updates
                                                                    if u["kind"] == k and u["dof"] > 0] or [math.nan]))}
                          for k in kinds}
    for stage in ("detect_ms", "match_ms", "track_ms", "filter_ms"):
        vals = [r[stage] for r in frame_rows if stage in r]
        if vals:
            summary[f"median_{stage}"] = float(np.median(vals))
    return {"series": series, "frames": frame_rows, "updates": res.updates, "summary": summary,
            "tum": np.column_stack([t, est_pf, q_pf])}


def write_navigation(result: dict[str, Any], out: str | Path, *, plots: bool = True) -> list[Path]:
    """Write ``series.csv``, ``frames.csv``, ``updates.csv``, ``trajectory_pf.tum``,
    ``summary.json`` and the figures into ``out`` (atomic files)."""
    from lunarsim.datasets.atomic import write_bytes

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    written = []

    def csv_bytes(rows: list[dict[str, Any]]) -> bytes:
        if not rows:
            return b""
        keys: list[str] = []
        for r in rows:
            keys += [k for k in r if k not in keys]
        lines = [",".join(keys)]
        for r in rows:
            lines.append(",".join(_fmt(r.get(k, "")) for k in keys))
        return ("\n".join(lines) + "\n").encode()

    s = result["series"]
    n = len(s["t_s"])
    rows = [{k: v[i] for k, v in s.items()} for i in range(n)]
    for name, data in (("series.csv", csv_bytes(rows)), ("frames.csv", csv_bytes(result["frames"])),
                       ("updates.csv", csv_bytes(result["updates"]))):
        write_bytes(out / name, data)
        written.append(out / name)
    tum = "\n".join(" ".join(f"{x:.9f}" if j == 0 else f"{x:.6f}" for j, x in enumerate(row)) for row in result["tum"])
    write_bytes(out / "trajectory_pf.tum", (tum + "\n").encode())
    written.append(out / "trajectory_pf.tum")
    write_bytes(out / "summary.json", (json.dumps(result["summary"], indent=2) + "\n").encode())
    written.append(out / "summary.json")
    if plots and n:
        written += _plots(result, out)
    return written


def _fmt(v) -> str:
    if isinstance(v, (bool, np.bool_)):
        return str(int(v))
    if isinstance(v, (float, np.floating)):
        return "" if not math.isfinite(v) else f"{float(v):.9g}"
    return str(v)


def _save(fig, out: Path, stem: str) -> list[Path]:
    """Write ``fig`` as ``stem.png`` and ``stem.pdf`` (atomic files) and close it."""
    import io

    import matplotlib.pyplot as plt

    from lunarsim.datasets.atomic import write_bytes

    paths = []
    for ext in ("png", "pdf"):
        buf = io.BytesIO()
        fig.savefig(buf, format=ext, dpi=120)
        write_bytes(out / f"{stem}.{ext}", buf.getvalue())
        paths.append(out / f"{stem}.{ext}")
    plt.close(fig)
    return paths


def _plots(result: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt


    s, summ = result["series"], result["summary"]
    t = s["t_s"] - s["t_s"][0]
    paths = []
    fig, axes = plt.subplots(3, 3, figsize=(12, 8), sharex=True)
    for r, (name, unit, scale) in enumerate((("position", "m", 1.0), ("velocity", "m_s", 1.0),
                                             ("attitude", "rad", math.degrees(1.0)))):
        for c, ax_name in enumerate(("e", "n", "u") if name != "attitude" else ("x", "y", "z")):
            ax = axes[r, c]
            e = s[f"{name}_error_{ax_name}_{unit}"] * scale
            sg = 3 * s[f"{name}_sigma_{ax_name}_{unit}"] * scale
            ax.plot(t, e, lw=1, label="error")
            ax.plot(t, sg, "r--", lw=0.8, label="±3σ (filter)")
            ax.plot(t, -sg, "r--", lw=0.8)
            tail = t >= t[0] + 0.2 * (t[-1] - t[0])  # the initial transient would hide the rest
            if tail.sum() > 2:
                lim = 1.5 * max(np.nanmax(sg[tail]), np.nanmax(np.abs(e[tail])), 1e-9)
                ax.set_ylim(-lim, lim)
            lab = {"m": "m", "m_s": "m/s", "rad": "deg"}[unit]
            ax.set_ylabel(f"{name} {ax_name} [{lab}]")
            ax.grid(alpha=0.3)
            if r == 2:
                ax.set_xlabel("time since start [s]")
    axes[0, 0].legend(fontsize=8)
    fig.suptitle("Closed-loop navigation error (site ENU; attitude: body rotation error); "
                 "axes scaled to the last 80 % of the run")
    fig.tight_layout()
    paths += _save(fig, out, "errors")
    fig, ax = plt.subplots(figsize=(8, 4))
    for k in ("position", "velocity", "attitude"):
        ax.semilogy(t, np.maximum(s[f"nees_{k}"], 1e-6), lw=1, label=k)
    lo, hi = summ["nees_bounds_95"]
    ax.axhline(lo, color="k", ls=":", lw=0.8)
    ax.axhline(hi, color="k", ls=":", lw=0.8, label="95 % chi-square bounds (n = 3)")
    ax.set_xlabel("time since start [s]")
    ax.set_ylabel("NEES")
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    fig.tight_layout()
    paths += _save(fig, out, "nees")
    return paths
