"""Monte Carlo studies of the navigation filter on behavioural measurements.

A study runs the error-state EKF (:func:`lunarsim.nav.ekf.run_filter`) ``runs`` times on one
truth trajectory (the scenario's), each run with its own dispersed initial estimate (drawn
from the initial covariance, the descent-orbit-insertion knowledge) and its own measurement
errors (:mod:`lunarsim.nav.behaviour`), and scores the estimates.

Seeding (DESIGN.md): run k draws from ``lunarsim.rng.seed_sequence(seed, "nav.montecarlo", k)``
= ``np.random.SeedSequence(seed, spawn_key=(50, k))`` (:data:`STAGE`; children: dispersion,
measurements), so its numbers do
not depend on the worker count, the order or the other runs; the same run index gets the
same draws in every strategy / suite of a comparison (common random numbers).

Frames of the outputs
    Position and velocity errors (truth - estimate) in the axes of the landing-site ENU
    frame (``site``: east, north, up at the site; the velocity error is the difference of
    the *inertial* velocities expressed in those axes), attitude error the 3-dof right
    perturbation ``dtheta`` (``q_true = q_est exp(dtheta)``) in body axes. NEES uses the
    filter's covariance blocks (frame-invariant). The TUM files hold the estimate in the site
    frame: ``t tx ty tz qx qy qz qw`` with ``q_site_from_body``, scalar last.
Consistency (REFERENCE.md)
    Over M runs the mean NEES of an n-dof block should lie in
    ``[chi2.ppf(0.025, M n), chi2.ppf(0.975, M n)] / M``; ``nees_inside_fraction`` is the
    fraction of output times where it does. NIS per update kind: mean NIS / dof and the
    fraction of updates inside the two-sided 95 % chi-square(dof) interval.
Outputs (folder ``-o DIR``)
    ``manifest.json`` (resolved inputs, seeds, study key), ``runs/run_NNNN.npz`` (one per run,
    atomic, the resume state), ``runs.csv`` (per run: final and RMS errors, mean NEES, update
    counts), ``series.csv`` (long format: run, t, quantity, axis, error, sigma),
    ``envelopes.csv`` (per time: MC mean / std and filter sigma per axis, mean NEES per block
    and its bounds), ``summary.json``, ``tum/`` (estimated trajectories and the truth),
    ``figures/``. A folder holding another study is refused; the same study resumes.
"""

from __future__ import annotations

import concurrent.futures as cf
import csv
import hashlib
import io
import json
import logging
import math
import multiprocessing
import os
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pydantic import Field
from scipy.spatial.transform import Rotation

from lunarsim.errors import ConfigError, InputError, OutputError
from lunarsim.rng import STAGES, seed_sequence
from lunarsim.schema import Section

from .behaviour import BehaviourConfig, Scene, build_scene, generate

log = logging.getLogger(__name__)

#: SeedSequence stage of Monte Carlo runs (``spawn_key=(STAGE, run)``), lunarsim.rng.STAGES["nav.montecarlo"]
STAGE = STAGES["nav.montecarlo"]
#: Strategies (thesis §10.4-10.6): name -> (crater_mode, relative_mode) of FilterConfig.
STRATEGIES: dict[str, tuple[str, str]] = {
    "tight": ("tight", "epipolar"),
    "loose": ("loose", "epipolar"),
    "no_crater": ("off", "epipolar"),
    "pseudo_absolute": ("tight", "pseudo_absolute"),
    "augmentation": ("tight", "augmentation"),
    "no_relative": ("tight", "off"),
}
#: Sensor suites (thesis §10.7-10.8): name -> measurement kinds fed to the filter.
SUITES: dict[str, tuple[str, ...]] = {
    "imu": (),
    "star_tracker": ("star_tracker",),
    "altimeter": ("star_tracker", "altimeter"),
    "crater": ("star_tracker", "altimeter", "crater"),
    "full": ("star_tracker", "altimeter", "crater", "relative"),
}
BLOCKS: dict[str, slice] = {"attitude": slice(0, 3), "position": slice(3, 6), "velocity": slice(6, 9),
                            "biases": slice(9, 15)}
#: NEES blocks of the optional IMU error states (FilterConfig.imu_error_states): block -> dof
#: (gyro and accelerometer together: scale factors 3 + 3, misalignments 6 + 6)
EXTRA_BLOCKS: dict[str, int] = {"scale_factor": 6, "misalignment": 12}
BLOCK_DOF: dict[str, int] = {"attitude": 3, "position": 3, "velocity": 3, "biases": 6, **EXTRA_BLOCKS}


def blocks_of(result: dict) -> list[str]:
    """NEES blocks present in a run result (the core four, then the IMU error blocks)."""
    return [b for b in BLOCK_DOF if f"nees_{b}" in result]
COMPARE = ("strategies", "suites")


class DispersionConfig(Section):
    """Initial-state dispersion (1-sigma per axis): the estimate starts at truth minus an
    error drawn from these and the filter is given the matching diagonal covariance.

    Defaults: a descent-orbit-insertion knowledge of 1 km / 1 m/s / 0.1 deg (project
    assumption); biases (``None``) from the IMU model (turn-on sigma and bias instability in
    quadrature)."""

    position_m: float = Field(1000.0, gt=0.0)
    velocity_m_s: float = Field(1.0, gt=0.0)
    attitude_deg: float = Field(0.1, gt=0.0)
    gyro_bias_deg_h: float | None = Field(None, gt=0.0)
    accel_bias_ug: float | None = Field(None, gt=0.0)


class MonteCarloConfig(Section):
    """A behavioural Monte Carlo study (``nav.montecarlo``)."""

    runs: int = Field(100, ge=1, le=100_000)
    start: str | float = "pdi"
    """Start: a trajectory event name (``pdi``, ``doi``, ``high_gate``...) or a time [s]."""
    end: str | float = "touchdown"
    record_step_s: float = Field(1.0, gt=0.0)
    """Step of the scored outputs (errors, NEES) [s]."""
    series_step_s: float = Field(5.0, gt=0.0)
    """Step of ``series.csv`` and the TUM files [s] (a multiple of record_step_s)."""
    strategy: Literal[tuple(STRATEGIES)] = "tight"  # type: ignore[valid-type]
    suite: Literal[tuple(SUITES)] = "full"  # type: ignore[valid-type]
    dispersion: DispersionConfig = Field(default_factory=DispersionConfig)
    behaviour: BehaviourConfig = Field(default_factory=BehaviourConfig)
    filter_overrides: dict[str, Any] = Field(default_factory=dict)
    """FilterConfig fields set for this study on top of ``nav.filter`` (e.g.
    ``propagation_dt_s: 1.0``); the strategy sets crater_mode / relative_mode."""


# ----------------------------------------------------------------------------- study context


@dataclass(frozen=True)
class Context:
    """Everything a worker needs (pickled once per worker)."""

    seed: int
    scene: Scene
    behaviour: BehaviourConfig
    dispersion: DispersionConfig
    filter_config: Any
    kinds: tuple[str, ...]
    record_t: NDArray[np.float64]
    truth_q_i: NDArray[np.float64]
    truth_p_i: NDArray[np.float64]
    truth_v_i: NDArray[np.float64]
    site_from_i: NDArray[np.float64]        # (M, 3, 3) rotation site axes <- inertial axes
    site_origin: NDArray[np.float64]        # (3,) site origin in site axes (subtract after rotating)
    phases: NDArray[np.str_] | None
    j2: bool
    filter_fn: Callable | None = None       # default lunarsim.nav.ekf.run_filter
    meta: dict = field(default_factory=dict)


def _event_time(traj, value, name: str) -> float:
    if isinstance(value, str):
        if value not in traj.events:
            raise ConfigError(f"nav.montecarlo.{name} = {value!r}: expected a time [s] or an event of the "
                              f"trajectory: {sorted(traj.events)}")
        return float(traj.events[value])
    t = float(value)
    if not traj.t_start <= t <= traj.t_end:
        raise ConfigError(f"nav.montecarlo.{name} = {value!r}: expected a time within the trajectory "
                          f"[{traj.t_start:.6g}, {traj.t_end:.6g}] s")
    return t


def filter_config_of(scenario, strategy: str, overrides: dict | None = None):
    """The scenario's FilterConfig (``nav.filter`` or the default) with ``overrides`` and the
    strategy's modes (validated: a bad override is a ConfigError naming the field)."""
    from pydantic import ValidationError

    from .filter_config import FilterConfig

    base = getattr(scenario.nav, "filter", None) or FilterConfig()
    crater, relative = STRATEGIES[strategy]
    doc = {**base.model_dump(exclude_unset=True), **(overrides or {}), "crater_mode": crater, "relative_mode": relative}
    try:
        return FilterConfig.model_validate(doc)
    except ValidationError as e:
        err = e.errors()[0]
        loc = ".".join(str(x) for x in err["loc"])
        raise ConfigError(f"nav.montecarlo.filter_overrides.{loc} = {err.get('input')!r}: {err['msg']}") from None


def build_context(scenario, config: MonteCarloConfig, *, trajectory=None, scene: Scene | None = None,
                  filter_fn: Callable | None = None) -> Context:
    """Truth, scene and settings of a study (the part shared by every run)."""
    from lunarsim.datasets.orbits import pf_from_inertial
    from lunarsim.datasets.trajectory import trajectory_from_scenario

    traj = trajectory or trajectory_from_scenario(scenario)
    t0, t1 = _event_time(traj, config.start, "start"), _event_time(traj, config.end, "end")
    if not t1 > t0 + 10 * config.behaviour.imu_step_s:
        raise ConfigError(f"nav.montecarlo: end {t1!r} s must be later than start {t0!r} s")
    fcfg = filter_config_of(scenario, config.strategy, config.filter_overrides)
    beh = config.behaviour
    if abs(beh.imu_step_s - fcfg.propagation_dt_s) > 1e-12:
        beh = beh.model_copy(update={"imu_step_s": fcfg.propagation_dt_s})
    if scene is None:
        scene = build_scene(scenario, traj, t_start=t0, t_end=t1, config=beh)
    t_last = float(scene.imu_t[-1])
    n = int(math.floor((t_last - t0) / config.record_step_s + 1e-9))
    rec = t0 + config.record_step_s * np.arange(0, n + 1)
    if rec[-1] < t_last - 1e-9:
        rec = np.append(rec, t_last)
    st = traj.state(rec)
    site_from_pf = traj.site.pf_from_site.inv()
    site_from_i = (site_from_pf * pf_from_inertial(rec)).as_matrix()
    seg = traj.segments[-1]
    phases = np.array([seg.phase_at(float(t)) for t in rec]) if hasattr(seg, "phase_at") else None
    return Context(
        seed=int(scenario.seed), scene=scene, behaviour=beh, dispersion=config.dispersion, filter_config=fcfg,
        kinds=SUITES[config.suite], record_t=rec, truth_q_i=st.inertial_from_body.as_quat(),
        truth_p_i=st.position_i, truth_v_i=st.velocity_i, site_from_i=site_from_i,
        site_origin=site_from_pf.apply(traj.site.origin_pf), phases=phases,
        j2=any(getattr(s, "j2", False) for s in traj.segments), filter_fn=filter_fn,
        meta={"t_start": t0, "t_end": t1, "strategy": config.strategy, "suite": config.suite},
    )


#: study contexts kept in a cache folder (the newest; older ones are deleted)
_CACHE_KEEP = 8


def code_key() -> str:
    """Hash (16 hex) of the lunarsim source (every ``.py`` file of its packages) and of the
    numpy / scipy / Python versions: a cached context is only reused by the code that built it."""
    import importlib.util
    import sys

    import scipy

    h = hashlib.sha256(f"{sys.version}|{np.__version__}|{scipy.__version__}".encode())
    for pkg in ("lunarsim", "lunarsim.terrain", "lunarsim.datasets", "lunarsim.nav", "lunarsim.render"):
        spec = importlib.util.find_spec(pkg)
        for root in (spec.submodule_search_locations or []) if spec else []:
            for f in sorted(Path(root).rglob("*.py")):
                h.update(f"{pkg}/{f.relative_to(root).as_posix()}".encode())
                h.update(f.read_bytes())
    return h.hexdigest()[:16]


def context_key(scenario, config: MonteCarloConfig) -> str:
    """Content key of :func:`build_context` (scenario, study settings but the run count, code)."""
    doc = {"scenario": json.loads(scenario.model_dump_json()),
           "montecarlo": json.loads(config.model_dump_json(exclude={"runs"})), "code": code_key()}
    return study_key(doc)


def cached_context(scenario, config: MonteCarloConfig, cache_dir: str | Path, *,
                   filter_fn: Callable | None = None) -> tuple[Context, bool]:
    """:func:`build_context` through a content-keyed cache folder (``cache_dir/montecarlo/
    context_<key>.pkl``, key :func:`context_key`: the scenario, the study settings and the
    code): (context, True) when it was read from the cache. An unreadable entry is rebuilt;
    an unwritable folder only logs a warning."""
    import pickle

    folder = Path(cache_dir) / "montecarlo"
    path = folder / f"context_{context_key(scenario, config)}.pkl"
    if path.is_file():
        try:
            with open(path, "rb") as f:
                ctx = pickle.load(f)
            if isinstance(ctx, Context):
                return replace(ctx, filter_fn=filter_fn), True
        except Exception as e:  # noqa: BLE001 - a damaged cache entry is rebuilt
            log.warning("%s: unreadable (%s), rebuilt", path, e)
    ctx = build_context(scenario, config, filter_fn=filter_fn)
    try:
        from lunarsim.datasets.atomic import write_bytes

        folder.mkdir(parents=True, exist_ok=True)
        write_bytes(path, pickle.dumps(replace(ctx, filter_fn=None), protocol=pickle.HIGHEST_PROTOCOL),
                    fsync=False, sync_dir=False)
        old = sorted(folder.glob("context_*.pkl"), key=lambda q: q.stat().st_mtime, reverse=True)[_CACHE_KEEP:]
        for q in old:
            q.unlink(missing_ok=True)
    except OSError as e:
        log.warning("%s: context not cached: %s", folder, e)
    return ctx, False


def _phase_fn(ctx: Context):
    if ctx.phases is None:
        return None
    t, ph = ctx.record_t, ctx.phases

    def phase_at(tq: float) -> str:
        return str(ph[min(max(int(np.searchsorted(t, tq, side="right")) - 1, 0), len(t) - 1)])

    return phase_at


def initial_covariance(dispersion: DispersionConfig, imu_config) -> NDArray[np.float64]:
    """(15, 15) diagonal initial covariance, order [dtheta, dp, dv, dbg, dba]."""
    d = dispersion
    g = (math.radians(d.gyro_bias_deg_h) / 3600.0 if d.gyro_bias_deg_h is not None
         else math.hypot(imu_config.gyro_bias, imu_config.gyro_bias_instability))
    a = (d.accel_bias_ug * 9.80665e-6 if d.accel_bias_ug is not None
         else math.hypot(imu_config.accel_bias, imu_config.accel_bias_instability))
    sig = np.repeat([math.radians(d.attitude_deg), d.position_m, d.velocity_m_s, g, a], 3)
    return np.diag(sig**2)


def run_rngs(seed: int, run: int) -> tuple[np.random.Generator, np.random.Generator]:
    """(dispersion, measurement) generators of run ``run``."""
    ss = seed_sequence(int(seed), "nav.montecarlo", int(run))
    a, b = ss.spawn(2)
    return np.random.default_rng(a), np.random.default_rng(b)


def _measurement_list(meas, kinds: Sequence[str], fcfg) -> list:
    want = []
    for k in kinds:
        if k == "crater":
            want += {"tight": ["crater_los"], "loose": ["position_fix"]}.get(fcfg.crater_mode, [])
        elif k == "relative":
            want += [] if fcfg.relative_mode == "off" else ["features"]
        else:
            want.append(k)
    return meas.all(want)


def run_one(ctx: Context, run: int) -> dict[str, NDArray]:
    """One Monte Carlo run: measurements, dispersed start, filter, errors at the record times."""
    r_disp, r_meas = run_rngs(ctx.seed, run)
    t_gen, c_gen = time.perf_counter(), time.process_time()
    fc = ctx.filter_config  # draw only what the filter uses (each kind has its own stream)
    meas = generate(ctx.scene, ctx.behaviour, r_meas, map_key=(ctx.seed << 20) ^ run,
                    fixes="crater" in ctx.kinds and fc.crater_mode == "loose",
                    features="relative" in ctx.kinds and fc.relative_mode != "off")
    t_gen, c_gen = time.perf_counter() - t_gen, time.process_time() - c_gen
    imu_cfg = ctx.scene.imu_config
    cov0 = initial_covariance(ctx.dispersion, imu_cfg)
    e0 = r_disp.standard_normal(15) * np.sqrt(np.diag(cov0))
    bg0, ba0 = meas.gyro_bias[0], meas.accel_bias[0]
    if ctx.filter_fn is None:
        from .ekf import InitialState, run_filter
    else:
        run_filter = ctx.filter_fn
        from .ekf import InitialState
    q_true = Rotation.from_quat(ctx.truth_q_i[0])
    init = InitialState(
        t=float(ctx.record_t[0]), q_inertial_from_body=(q_true * Rotation.from_rotvec(-e0[0:3])).as_quat(),
        position_i=ctx.truth_p_i[0] - e0[3:6], velocity_i=ctx.truth_v_i[0] - e0[6:9],
        gyro_bias=bg0 - e0[9:12], accel_bias=ba0 - e0[12:15], cov=cov0)
    from .filter_config import FilterConfig

    # rebuilt from its fields in this process: a worker's FilterConfig class is its own
    fcfg = FilterConfig.model_validate(ctx.filter_config.model_dump(exclude_unset=True))
    t_f, c_f = time.perf_counter(), time.process_time()
    # the behavioural terrain is the reference sphere: the filter's default ray caster
    res = run_filter(init, meas.imu, _measurement_list(meas, ctx.kinds, fcfg), config=fcfg,
                     imu_config=imu_cfg, camera=ctx.scene.camera, raycast=None,
                     phase_at=_phase_fn(ctx), j2=ctx.j2, record_times=ctx.record_t)
    t_f, c_f = time.perf_counter() - t_f, time.process_time() - c_f
    return score_run(ctx, res, meas, run=run, gen_s=t_gen, filter_s=t_f, cpu_s=(c_gen, c_f))


def _interp(t, tk, x):
    return np.stack([np.interp(t, tk, x[:, i]) for i in range(x.shape[1])], axis=1)


def score_run(ctx: Context, res, meas, *, run: int, gen_s: float = 0.0, filter_s: float = 0.0,
              cpu_s: tuple[float, float] = (0.0, 0.0)) -> dict[str, NDArray]:
    """Errors, sigmas and NEES of one filter result at the context's record times."""
    t = np.asarray(res.t, dtype=np.float64)
    idx = np.searchsorted(ctx.record_t, t - 1e-6)
    if len(t) != len(ctx.record_t) or np.max(np.abs(ctx.record_t[np.minimum(idx, len(ctx.record_t) - 1)] - t)) > 1e-6:
        raise InputError(f"filter outputs at {len(t)} times: expected the {len(ctx.record_t)} record times")
    bg = _interp(t, meas.imu.t, meas.gyro_bias)
    ba = _interp(t, meas.imu.t, meas.accel_bias)
    q_est = Rotation.from_quat(res.q_inertial_from_body)
    e = np.zeros((len(t), 15))
    e[:, 0:3] = (q_est.inv() * Rotation.from_quat(ctx.truth_q_i)).as_rotvec()
    e[:, 3:6] = ctx.truth_p_i - res.position_i
    e[:, 6:9] = ctx.truth_v_i - res.velocity_i
    e[:, 9:12] = bg - res.gyro_bias
    e[:, 12:15] = ba - res.accel_bias
    cov = np.asarray(res.cov)
    nees = {}
    for name, sl in BLOCKS.items():
        p = cov[:, sl, sl]
        x = e[:, sl]
        nees[name] = np.einsum("ni,ni->n", x, np.linalg.solve(p, x[:, :, None])[:, :, 0])
    blocks = getattr(res, "imu_error_blocks", None) or {}
    if blocks:  # the optional IMU error states: truth from the run's sensor matrices
        from .imu_propagation import ImuErrorLayout

        xs, cx = np.asarray(res.imu_errors), np.asarray(res.imu_error_cov)
        for g in EXTRA_BLOCKS:  # (the Gauss-Markov bias states are scored in the total bias)
            if f"gyro_{g}" not in blocks:
                continue
            n_x = xs.shape[1]
            cols = np.r_[np.arange(n_x)[blocks[f"gyro_{g}"]], np.arange(n_x)[blocks[f"accel_{g}"]]]
            x = ImuErrorLayout([g]).truth(meas.gyro_matrix, meas.accel_matrix)[None, :] - xs[:, cols]
            p = cx[:, cols[:, None], cols[None, :]]
            nees[g] = np.einsum("ni,ni->n", x, np.linalg.solve(p, x[:, :, None])[:, :, 0])
    r = ctx.site_from_i
    pos_site = np.einsum("nij,nj->ni", r, e[:, 3:6])
    vel_site = np.einsum("nij,nj->ni", r, e[:, 6:9])
    sig_pos = np.sqrt(np.einsum("nij,njk,nik->ni", r, cov[:, 3:6, 3:6], r))
    sig_vel = np.sqrt(np.einsum("nij,njk,nik->ni", r, cov[:, 6:9, 6:9], r))
    sig_att = np.sqrt(np.einsum("nii->ni", cov[:, 0:3, 0:3]))
    est_p_site = np.einsum("nij,nj->ni", r, res.position_i) - ctx.site_origin
    site_from_i_rot = Rotation.from_matrix(r)
    q_site = (site_from_i_rot * q_est).as_quat()
    from scipy.stats import chi2

    ups = res.updates or []
    kinds = sorted({str(u.get("kind")) for u in ups})
    nis_rows = []
    for k in kinds:
        u = [x for x in ups if str(x.get("kind")) == k]
        acc = [x for x in u if x.get("accepted")]
        nis = np.array([float(x.get("nis", math.nan)) for x in acc])
        dof = np.array([float(x.get("dof", math.nan)) for x in acc])
        ok = np.isfinite(nis) & np.isfinite(dof) & (dof > 0)
        inside = ((nis[ok] >= chi2.ppf(0.025, dof[ok])) & (nis[ok] <= chi2.ppf(0.975, dof[ok]))) if ok.any() else np.zeros(0)
        nis_rows.append((k, len(u), len(acc), float(np.mean(nis[ok] / dof[ok])) if ok.any() else math.nan,
                         float(np.mean(inside)) if ok.any() else math.nan))
    return {
        "run": np.array(run), "t": t, "err_pos_site": pos_site, "err_vel_site": vel_site, "err_att_body": e[:, 0:3],
        "err_bias": e[:, 9:15], "sig_pos_site": sig_pos, "sig_vel_site": sig_vel, "sig_att_body": sig_att,
        **{f"nees_{k}": v for k, v in nees.items()},
        "est_p_site": est_p_site, "est_q_site_from_body": q_site,
        "nis_kind": np.array([x[0] for x in nis_rows], dtype=str),
        "nis_stats": np.array([x[1:] for x in nis_rows], dtype=np.float64).reshape(-1, 4),
        "times": np.array([gen_s, filter_s, *cpu_s]),
    }


# ----------------------------------------------------------------------------- pool


_WORKER_CTX: dict[str, Any] = {}


def _single_thread_blas() -> None:
    """One BLAS thread in this process (the bundled OpenBLAS of numpy / scipy wheels; others
    are left alone): a run's matrices are small (<= ~50 x 50) and the pool already has one
    process per core, so BLAS threads only oversubscribe the cores (~10 % more CPU per run)."""
    import ctypes
    import glob

    import scipy

    for pkg in (np, scipy):
        for lib in glob.glob(os.path.join(os.path.dirname(pkg.__file__) + ".libs", "lib*openblas*.so*")):
            try:
                so = ctypes.CDLL(lib)
            except OSError:
                continue
            for name in ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                         "openblas_set_num_threads64_", "openblas_set_num_threads"):
                fn = getattr(so, name, None)
                if fn is not None:
                    fn(1)
                    break


def _worker_warm() -> None:
    """Pool initializer: one BLAS thread, the imports of a run (and of the figures), done
    while the parent still builds the context (a spawned worker starts bare: ~3 s of imports
    each)."""
    _single_thread_blas()
    from . import behaviour, ekf, kernels  # noqa: F401

    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot  # noqa: F401
    except ImportError:  # figures are optional in a worker
        pass


def _worker_context(path: str) -> Context:
    """The study context pickled at ``path`` by the parent, read once per worker."""
    if _WORKER_CTX.get("path") != path:
        import pickle

        with open(path, "rb") as f:
            _WORKER_CTX["ctx"] = pickle.load(f)
        _WORKER_CTX["path"] = path
    return _WORKER_CTX["ctx"]


def _worker_run(path: str, run: int) -> dict[str, NDArray]:
    return run_one(_worker_context(path), run)


def _worker_figures(env: dict, results: list, out: str, title: str, only: tuple[str, ...]) -> None:
    from .montecarlo_figures import study_figures

    study_figures(env, results, Path(out), title=title, only=only)


def start_pool(workers: int) -> cf.ProcessPoolExecutor:
    """A spawn process pool of ``workers`` whose workers import what a run needs as they
    start (:func:`run_many` ``pool``): start it before building the context so that the
    start-up overlaps it."""
    pool = cf.ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                                  initializer=_worker_warm)
    pool.submit(_noop)  # the first submit spawns the workers (a pool alone starts none)
    return pool


def _noop() -> None:
    return None


def run_many(ctx: Context, runs: Sequence[int], *, workers: int = 1,
             on_result: Callable[[int, dict], None] | None = None, scheduler: str | None = None,
             pool: cf.ProcessPoolExecutor | None = None) -> dict[int, dict]:
    """Run the given run indices in this process (workers == 1), on a spawn process pool
    (``pool``: that one, e.g. from :func:`start_pool`, left running) or, with ``scheduler``, on
    Dask (``"local"``: a LocalCluster of ``workers`` processes, one thread each;
    ``tcp://host:port``: an existing cluster); ``on_result(run, result)`` as each finishes (in
    completion order). A run's numbers depend only on (seed, run): the same for every
    scheduler and worker count. A script calling this with workers > 1 needs the
    ``if __name__ == "__main__":`` guard (spawn re-imports it). The pool's workers read the
    context once each from a temporary pickle file."""
    out: dict[int, dict] = {}
    if scheduler is not None:
        _run_dask(ctx, runs, scheduler, workers, out, on_result)
        return out
    if pool is None and (workers <= 1 or len(runs) <= 1):
        for k in runs:
            out[k] = run_one(ctx, k)
            if on_result:
                on_result(k, out[k])
        return out
    if not runs:
        return out
    import pickle
    import tempfile

    own = pool is None
    fd, path = tempfile.mkstemp(prefix="lunarsim_mc_context_", suffix=".pkl")
    try:
        with os.fdopen(fd, "wb") as f:
            pickle.dump(ctx, f, protocol=pickle.HIGHEST_PROTOCOL)
        if own:
            pool = start_pool(workers)
        futs = {pool.submit(_worker_run, path, k): k for k in runs}
        try:
            for f in cf.as_completed(futs):
                k = futs[f]
                out[k] = f.result()
                if on_result:
                    on_result(k, out[k])
        finally:
            for f in futs:
                f.cancel()
    finally:
        if own and pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)
        try:
            os.unlink(path)
        except OSError:
            pass
    return out


def _run_dask(ctx: Context, runs: Sequence[int], scheduler: str, workers: int, out: dict,
              on_result: Callable[[int, dict], None] | None) -> None:
    """:func:`run_many` on Dask (the context scattered once to every worker)."""
    if not runs:
        return
    from distributed import as_completed

    from lunarsim.datasets.parallel import _Dask

    dask = _Dask(scheduler, workers)
    try:
        shared = dask.client.scatter(ctx, broadcast=True)
        futs = {dask.client.submit(run_one, shared, int(k), pure=False): int(k) for k in runs}
        try:
            for f in as_completed(list(futs)):
                k = futs[f]
                out[k] = f.result()
                if on_result:
                    on_result(k, out[k])
        finally:
            dask.client.cancel(list(futs))
    finally:
        dask.close()


# ----------------------------------------------------------------------------- aggregation


def nees_bounds(n_runs: int, dof: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided bounds of the mean NEES (or NIS) of ``n_runs`` runs of a ``dof``-dimensional
    block: ``chi2.ppf((1 -+ p) / 2, n_runs dof) / n_runs``."""
    from scipy.stats import chi2

    if n_runs < 1 or dof < 1:
        raise InputError(f"n_runs = {n_runs!r}, dof = {dof!r}: expected integers >= 1")
    a = (1.0 - probability) / 2.0
    return float(chi2.ppf(a, n_runs * dof) / n_runs), float(chi2.ppf(1.0 - a, n_runs * dof) / n_runs)


def aggregate(results: Sequence[dict]) -> tuple[dict, dict[str, NDArray]]:
    """Summary (final errors, 3-sigma over runs, RMSE, NEES inside-bounds fractions, NIS) and
    per-time envelopes of a set of run results."""
    m = len(results)
    t = results[0]["t"]
    stack = {k: np.stack([r[k] for r in results]) for k in ("err_pos_site", "err_vel_site", "err_att_body",
                                                             "sig_pos_site", "sig_vel_site", "sig_att_body")}
    env: dict[str, NDArray] = {"t": t}
    for q in ("pos_site", "vel_site", "att_body"):
        e, s = stack[f"err_{q}"], stack[f"sig_{q}"]
        env[f"{q}_mean"] = e.mean(axis=0)
        env[f"{q}_std"] = e.std(axis=0, ddof=1) if m > 1 else np.zeros_like(e[0])
        env[f"{q}_sigma"] = np.sqrt(np.mean(s**2, axis=0))
    summary: dict[str, Any] = {"runs": m}
    for b in blocks_of(results[0]):
        n = BLOCK_DOF[b]
        mean = np.mean(np.stack([r[f"nees_{b}"] for r in results]), axis=0)
        lo, hi = nees_bounds(m, n)
        env[f"nees_{b}_mean"] = mean
        env[f"nees_{b}_lo"] = np.full_like(mean, lo)
        env[f"nees_{b}_hi"] = np.full_like(mean, hi)
        live = np.isfinite(mean)
        summary[f"nees_{b}"] = {"mean": float(np.mean(mean[live])), "bounds": [lo, hi],
                                "inside_fraction": float(np.mean((mean[live] >= lo) & (mean[live] <= hi)))}
    fin = {q: stack[f"err_{q}"][:, -1] for q in ("pos_site", "vel_site", "att_body")}
    for q, scale, unit in (("pos_site", 1.0, "m"), ("vel_site", 1.0, "m_s"), ("att_body", math.degrees(1.0), "deg")):
        f = fin[q] * scale
        norm = np.linalg.norm(f, axis=1)
        rms_axis = np.sqrt(np.mean(f**2, axis=0))
        e_all = stack[f"err_{q}"] * scale
        summary[f"final_{q}"] = {
            f"rms_axis_{unit}": rms_axis.tolist(), f"three_sigma_axis_{unit}": (3 * rms_axis).tolist(),
            f"three_sigma_3d_{unit}": float(3 * np.sqrt(np.mean(norm**2))), f"median_norm_{unit}": float(np.median(norm)),
            f"max_norm_{unit}": float(norm.max()),
            f"rmse_over_time_{unit}": float(np.sqrt(np.mean(np.sum(e_all**2, axis=2)))),
        }
    nis: dict[str, list] = {}
    for r in results:
        for k, row in zip(r["nis_kind"].tolist(), r["nis_stats"], strict=True):
            nis.setdefault(k, []).append(row)
    summary["nis"] = {k: {"updates": float(np.sum([x[0] for x in v])), "accepted": float(np.sum([x[1] for x in v])),
                          "mean_nis_per_dof": float(np.nanmean([x[2] for x in v])),
                          "inside_95_fraction": float(np.nanmean([x[3] for x in v]))} for k, v in sorted(nis.items())}
    times = np.stack([r["times"] for r in results])
    summary["time_s"] = {"generate_mean": float(times[:, 0].mean()), "filter_mean": float(times[:, 1].mean())}
    if times.shape[1] >= 4:  # CPU seconds (the wall times above grow with the machine's load)
        summary["time_s"].update({"generate_cpu_mean": float(times[:, 2].mean()),
                                  "filter_cpu_mean": float(times[:, 3].mean())})
    return summary, env


def _fmt(v) -> str:
    if isinstance(v, (float, np.floating)):
        return repr(float(v)) if math.isfinite(v) else ""
    return str(v)


def _csv(cols: list[str], rows: list[list]) -> bytes:
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_fmt(v) for v in r])
    return buf.getvalue().encode("utf-8")


def runs_table(results: Sequence[dict]) -> bytes:
    """``runs.csv``: one row per run (final errors in site ENU / body axes, RMSE, mean NEES)."""
    cols = ["run", "t_final_s"]
    cols += [f"final_pos_{a}_m" for a in "enu"] + ["final_pos_norm_m"]
    cols += [f"final_vel_{a}_m_s" for a in "enu"] + ["final_vel_norm_m_s"]
    cols += [f"final_att_{a}_deg" for a in "xyz"] + ["final_att_norm_deg"]
    blocks = blocks_of(results[0]) if results else list(BLOCKS)
    cols += ["rmse_pos_m", "rmse_vel_m_s", "rmse_att_deg"] + [f"mean_nees_{b}" for b in blocks]
    rows = []
    for r in sorted(results, key=lambda r: int(r["run"])):
        p, v, a = r["err_pos_site"], r["err_vel_site"], np.degrees(r["err_att_body"])
        row = [int(r["run"]), float(r["t"][-1])]
        for x in (p, v, a):
            row += [float(c) for c in x[-1]] + [float(np.linalg.norm(x[-1]))]
        row += [float(np.sqrt(np.mean(np.sum(x**2, axis=1)))) for x in (p, v, a)]
        row += [float(np.mean(r[f"nees_{b}"])) for b in blocks]
        rows.append(row)
    return _csv(cols, rows)


def series_table(results: Sequence[dict], step: int) -> bytes:
    """``series.csv`` (long): run, t, quantity, axis, error, sigma (every ``step``-th record)."""
    rows = []
    names = (("pos_site", "position_site_m", "enu", 1.0), ("vel_site", "velocity_site_m_s", "enu", 1.0),
             ("att_body", "attitude_body_deg", "xyz", math.degrees(1.0)))
    for r in sorted(results, key=lambda r: int(r["run"])):
        sel = np.unique(np.r_[np.arange(0, len(r["t"]), step), len(r["t"]) - 1])
        for i in sel:
            for key, q, axes, s in names:
                for j, ax in enumerate(axes):
                    rows.append([int(r["run"]), float(r["t"][i]), q, ax, float(r[f"err_{key}"][i, j] * s),
                                 float(r[f"sig_{key}"][i, j] * s)])
            for b in blocks_of(r):
                rows.append([int(r["run"]), float(r["t"][i]), f"nees_{b}", "", float(r[f"nees_{b}"][i]), ""])
    return _csv(["run", "t_s", "quantity", "axis", "error", "sigma"], rows)


def envelopes_table(env: dict[str, NDArray]) -> bytes:
    cols, data = ["t_s"], [env["t"]]
    for q, axes in (("pos_site", "enu"), ("vel_site", "enu"), ("att_body", "xyz")):
        for stat in ("mean", "std", "sigma"):
            for j, ax in enumerate(axes):
                cols.append(f"{q}_{ax}_{stat}")
                data.append(env[f"{q}_{stat}"][:, j])
    for b in [b for b in BLOCK_DOF if f"nees_{b}_mean" in env]:
        for s in ("mean", "lo", "hi"):
            cols.append(f"nees_{b}_{s}")
            data.append(env[f"nees_{b}_{s}"])
    return _csv(cols, np.column_stack(data).tolist())


def tum_text(t: NDArray, p_site: NDArray, q_site_from_body: NDArray) -> bytes:
    """TUM trajectory text: ``timestamp tx ty tz qx qy qz qw`` (site frame [m], q scalar last)."""
    lines = ["# timestamp tx ty tz qx qy qz qw (site ENU frame [m], q_site_from_body scalar-last)"]
    for i in range(len(t)):
        lines.append(" ".join(f"{v:.9f}" for v in (t[i], *p_site[i], *q_site_from_body[i])))
    return ("\n".join(lines) + "\n").encode("ascii")


# ----------------------------------------------------------------------------- study on disk


def _write(path: Path, data: bytes) -> None:
    from lunarsim.datasets.atomic import write_bytes

    try:
        write_bytes(path, data, fsync=False, sync_dir=False)
    except OSError as e:
        raise OutputError(f"{path}: cannot write: {e}") from None


def study_key(doc: dict) -> str:
    return hashlib.sha256(json.dumps(doc, sort_keys=True, default=str).encode()).hexdigest()[:16]


def _prepare_dir(out: Path, key: str, manifest: dict) -> None:
    mpath = out / "manifest.json"
    if out.exists() and not out.is_dir():
        raise OutputError(f"-o {str(out)!r}: exists and is not a directory")
    if mpath.is_file():
        try:
            old = json.loads(mpath.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            old = {}
        if old.get("study_key") != key:
            raise OutputError(f"-o {str(out)!r} holds another Monte Carlo study (key {old.get('study_key')!r}, this "
                              f"one {key!r}: different scenario, settings or fits); choose a new folder or delete it")
    elif out.is_dir() and any(out.iterdir()):
        raise OutputError(f"-o {str(out)!r}: not empty and not a Monte Carlo study folder (no manifest.json); "
                          "choose a new or empty folder")
    try:
        (out / "runs").mkdir(parents=True, exist_ok=True)
        (out / "tum").mkdir(exist_ok=True)
    except OSError as e:
        raise OutputError(f"-o {str(out)!r}: cannot create: {e}") from None
    if not mpath.is_file():
        _write(mpath, (json.dumps(manifest, indent=1, sort_keys=True, default=str) + "\n").encode())


def _run_path(out: Path, k: int) -> Path:
    return out / "runs" / f"run_{k:04d}.npz"


def _save_run(out: Path, k: int, r: dict) -> None:
    buf = io.BytesIO()
    np.savez(buf, **r)
    _write(_run_path(out, k), buf.getvalue())


def _load_run(out: Path, k: int) -> dict | None:
    p = _run_path(out, k)
    if not p.is_file():
        return None
    try:
        with np.load(p, allow_pickle=False) as z:
            return {n: z[n] for n in z.files}
    except (OSError, ValueError, KeyError):
        log.warning("%s: unreadable, the run is redone", p)
        return None


def run_study(scenario, config: MonteCarloConfig, out: str | Path, *, workers: int = 1, fit_report: dict | None = None,
              scene: Scene | None = None, trajectory=None, filter_fn: Callable | None = None,
              figures: bool = True, scheduler: str | None = None, cache_dir: str | Path | None = None) -> dict:
    """Run (or resume) a Monte Carlo study and write its folder (module docstring);
    ``scheduler``: Dask (:func:`run_many`), else a process pool of ``workers``; ``cache_dir``:
    the study context (truth, scene) through :func:`cached_context` (when neither ``scene``
    nor ``trajectory`` is given).

    Returns the summary (also ``summary.json``)."""
    out = Path(out)
    resolved = {"scenario": json.loads(scenario.model_dump_json()), "montecarlo": json.loads(config.model_dump_json()),
                "fit": fit_report}
    key = study_key({**resolved, "filter_fn": None if filter_fn is None else f"{filter_fn.__module__}.{filter_fn.__qualname__}"})
    manifest = {"kind": "lunarsim.montecarlo", "schema_version": 1, "study_key": key, **resolved,
                "seeds": {"root": int(scenario.seed), "stage": STAGE,
                          "runs": f"SeedSequence({int(scenario.seed)}, spawn_key=({STAGE}, run)) for run in 0..{config.runs - 1}"},
                "frames": "errors: position/velocity site ENU axes, attitude body axes; TUM: site frame"}
    _prepare_dir(out, key, manifest)
    results: dict[int, dict] = {}
    for k in range(config.runs):
        r = _load_run(out, k)
        if r is not None:
            results[k] = r
    todo = [k for k in range(config.runs) if k not in results]
    if len(results):
        log.info("%s: resuming, %d of %d runs done", out, len(results), config.runs)
    # the pool starts first: its workers' spawn and imports overlap the context build here
    pool = start_pool(workers) if scheduler is None and workers > 1 and len(todo) > 1 else None
    try:
        return _run_study(scenario, config, out, key, results, todo, pool, workers=workers, scene=scene,
                          trajectory=trajectory, filter_fn=filter_fn, figures=figures, scheduler=scheduler,
                          cache_dir=cache_dir)
    finally:
        if pool is not None:
            pool.shutdown(wait=True, cancel_futures=True)


def _run_study(scenario, config: MonteCarloConfig, out: Path, key: str, results: dict, todo: list, pool, *,
               workers: int, scene, trajectory, filter_fn, figures: bool, scheduler: str | None,
               cache_dir: str | Path | None = None) -> dict:
    t_wall = time.perf_counter()
    from_cache = False
    if cache_dir is not None and scene is None and trajectory is None:
        ctx, from_cache = cached_context(scenario, config, cache_dir, filter_fn=filter_fn)
    else:
        ctx = build_context(scenario, config, trajectory=trajectory, scene=scene, filter_fn=filter_fn)
    t_ctx = time.perf_counter() - t_wall
    t_runs = time.perf_counter()
    results.update(run_many(ctx, todo, workers=workers, on_result=lambda k, r: _save_run(out, k, r),
                            scheduler=scheduler, pool=pool))
    t_runs = time.perf_counter() - t_runs
    ordered = [results[k] for k in range(config.runs)]
    summary, env = aggregate(ordered)
    summary.update({"strategy": config.strategy, "suite": config.suite, "kinds": list(SUITES[config.suite]),
                    "crater_mode": ctx.filter_config.crater_mode, "relative_mode": ctx.filter_config.relative_mode,
                    "t_start_s": ctx.meta["t_start"], "t_end_s": ctx.meta["t_end"], "study_key": key})
    summary["time_s"].update({"context": t_ctx, "context_cached": from_cache, "runs_wall": t_runs, "runs_done_now": len(todo), "workers": workers,
                              "scheduler": scheduler or "process_pool"})
    step = max(1, int(round(config.series_step_s / config.record_step_s)))
    fig_title = f"{config.strategy} / {config.suite}, {config.runs} runs"
    fig_jobs = []
    if figures and pool is not None:  # drawn by the idle workers while this process writes the tables
        from .montecarlo_figures import STUDY_FIGURES

        slim = [{k: v for k, v in r.items() if k.startswith("err_")} for r in ordered[:50]]
        fig_jobs = [pool.submit(_worker_figures, env, slim, str(out / "figures"), fig_title, (name,))
                    for name in STUDY_FIGURES]
    _write(out / "runs.csv", runs_table(ordered))
    _write(out / "series.csv", series_table(ordered, step))
    _write(out / "envelopes.csv", envelopes_table(env))
    for r in ordered:
        sel = np.unique(np.r_[np.arange(0, len(r["t"]), step), len(r["t"]) - 1])
        _write(out / "tum" / f"run_{int(r['run']):04d}.txt", tum_text(r["t"][sel], r["est_p_site"][sel],
                                                                       r["est_q_site_from_body"][sel]))
    sel = np.unique(np.r_[np.arange(0, len(ctx.record_t), step), len(ctx.record_t) - 1])
    p_true = np.einsum("nij,nj->ni", ctx.site_from_i, ctx.truth_p_i) - ctx.site_origin
    q_true = (Rotation.from_matrix(ctx.site_from_i) * Rotation.from_quat(ctx.truth_q_i)).as_quat()
    _write(out / "tum" / "truth.txt", tum_text(ctx.record_t[sel], p_true[sel], q_true[sel]))
    _write(out / "summary.json", (json.dumps(summary, indent=1, sort_keys=True) + "\n").encode())
    for f in fig_jobs:
        f.result()
    if figures and not fig_jobs:
        from .montecarlo_figures import study_figures

        study_figures(env, ordered, out / "figures", title=fig_title)
    return summary


COMPARISON_COLUMNS = [
    "study", "strategy", "suite", "runs", "final_pos_3sigma_3d_m", "final_pos_median_m", "final_vel_3sigma_3d_m_s",
    "final_vel_median_m_s", "final_att_3sigma_3d_deg", "rmse_pos_m", "nees_position_inside", "nees_velocity_inside",
    "nees_attitude_inside", "nees_biases_inside", "nees_position_mean", "filter_s_per_run", "runs_wall_s"]


def comparison_row(name: str, s: dict) -> list:
    return [name, s["strategy"], s["suite"], s["runs"], s["final_pos_site"]["three_sigma_3d_m"],
            s["final_pos_site"]["median_norm_m"], s["final_vel_site"]["three_sigma_3d_m_s"],
            s["final_vel_site"]["median_norm_m_s"], s["final_att_body"]["three_sigma_3d_deg"],
            s["final_pos_site"]["rmse_over_time_m"], s["nees_position"]["inside_fraction"],
            s["nees_velocity"]["inside_fraction"], s["nees_attitude"]["inside_fraction"],
            s["nees_biases"]["inside_fraction"], s["nees_position"]["mean"], s["time_s"]["filter_mean"],
            s["time_s"]["runs_wall"]]


def run_comparison(scenario, config: MonteCarloConfig, out: str | Path, compare: str, *, workers: int = 1,
                   fit_report: dict | None = None, filter_fn: Callable | None = None, figures: bool = True,
                   study_figures: bool | None = None, scheduler: str | None = None) -> list[dict]:
    """Every strategy (``compare="strategies"``, the configured suite) or every suite
    (``"suites"``, the configured strategy) as sub-studies ``DIR/<name>``, then
    ``comparison.csv`` / ``comparison.json`` and the comparison figure (``study_figures``:
    each sub-study's own figures too, default ``figures``)."""
    if compare not in COMPARE:
        raise InputError(f"--compare = {compare!r}: expected one of {COMPARE}")
    out = Path(out)
    names = list(STRATEGIES) if compare == "strategies" else list(SUITES)
    from lunarsim.datasets.trajectory import trajectory_from_scenario

    traj = trajectory_from_scenario(scenario)
    scene = None
    rows, summaries = [], []
    for name in names:
        cfg = config.model_copy(update={"strategy": name} if compare == "strategies" else {"suite": name})
        if scene is None:
            ctx = build_context(scenario, cfg, trajectory=traj, filter_fn=filter_fn)
            scene = ctx.scene
        s = run_study(scenario, cfg, out / name, workers=workers, fit_report=fit_report, scene=scene, trajectory=traj,
                      filter_fn=filter_fn, figures=figures if study_figures is None else study_figures,
                      scheduler=scheduler)
        summaries.append(s)
        rows.append(comparison_row(name, s))
    _write(out / "comparison.csv", _csv(COMPARISON_COLUMNS, rows))
    _write(out / "comparison.json", (json.dumps(summaries, indent=1, sort_keys=True) + "\n").encode())
    if figures:
        from .montecarlo_figures import comparison_figure

        comparison_figure(out, names, title=f"{compare}: {config.runs} runs each")
    return summaries


def default_workers() -> int:
    return max(1, min(len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1, 8))
