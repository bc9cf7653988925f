"""Error-state extended Kalman filter of the vision-aided lander (Simard Bilodeau thesis ch. 8).

State and propagation: :mod:`lunarsim.nav.imu_propagation` (nominal ``q_inertial_from_body``,
``p_i``, ``v_i``, ``b_g``, ``b_a``; error state ``[dtheta, dp, dv, dbg, dba]``, right
attitude perturbation ``q_true = q_est * exp(dtheta)``). Measurement models:
:mod:`lunarsim.nav.updates`. Records: :mod:`lunarsim.nav.measurements`.

IMU error states (``FilterConfig.imu_error_states``, default all)
    After the 15 core states (columns 15:nc): ``scale_factor`` (3 gyro + 3 accelerometer),
    ``misalignment`` (6 + 6 off-diagonal entries), ``bias_gauss_markov`` (3 + 3 first-order
    Gauss-Markov bias parts; the core biases are then the turn-on constants), in the order of
    :class:`lunarsim.nav.imu_propagation.ImuErrorLayout`, prior 1-sigma from the IMU spec. The
    increments are corrected as ``(I + E)^-1 (measured - (b + b_gm) dt)``.
    :attr:`FilterResult.cov` and the bias outputs hold the *total* bias (turn-on + Gauss-Markov)
    and its covariance; the extra states' values and covariance are ``imu_errors`` /
    ``imu_error_cov``. Clone and feature states follow at columns nc:. On the reference landing
    (fast preset) the mean NEES of every block stays inside its 95 % bounds only with all
    three (benchmarks/bench_montecarlo.py).

Updates
    Joseph form, chi-square gating at ``gate_probability``; star tracker (3 dof), altimeter
    (1), crater tight (2 per crater, each crater gated alone then one batch; the catalog sigma
    enters through the Jacobian w.r.t. the landmark; ``crater_map_tie = "repeated"``: the k-th
    observation of a crater id gets the effective noise that counts its fixed catalog error
    once, :func:`lunarsim.nav.updates.repeated_tie_noise`), crater loose (3, position fix),
    relative optical (``relative_mode``):

    * ``pseudo_absolute``: at a track's first sighting its terrain point is ray-cast from the
      estimated pose and then held fixed; later sightings are line-of-sight updates against
      it, like catalog craters. Its correlation with the state: ``pseudo_absolute_correlation
      = "schmidt"`` (default) keeps the point as a Schmidt *consider* state (in the covariance
      with its exact cross-covariances, never corrected, never shrunk: consistent; costs as
      much covariance as augmentation), ``"inflate"`` keeps only its own covariance
      ``J P J' + pixel + terrain`` times ``pseudo_absolute_inflation`` and ignores the
      correlation (cheap, but over-confident: points initialised from an already-updated
      state feed back the same position information).
    * ``augmentation``: up to ``max_features`` points (planet-fixed, static) join the state,
      initialised by ray casting with their full cross-covariance; line-of-sight updates;
      a point leaves the state when its track is absent from an image.
    * ``epipolar``: stochastic cloning of the pose ``[dtheta, dp]`` at the previous image
      (re-cloned once the baseline exceeds ``epipolar_min_baseline_m``); one scalar residual
      ``x2' [t x] R21 x1`` (unit t) per track seen in both images.

    :attr:`FilterResult.cov` keeps the core 15 x 15 block (clone at columns nc:nc+6).
Delays
    A measurement with ``t_available > t`` is applied at ``t``: the filter restores the last
    history snapshot (taken at every output step while any measurement is late) at or before
    ``t``, applies it, re-applies the measurements already used after the snapshot and
    re-propagates with the stored IMU to the present. Cost: one re-propagation of the delay
    (delay / ``propagation_dt_s`` covariance steps) plus the replayed updates, per late
    measurement. The recorded outputs are the real-time estimates (not rewritten).
Phases
    ``sensors_by_phase`` with ``phase_at(t)``: a disabled measurement is logged
    (``status = "disabled"``) and not used.
Split samples
    Measurements taken between grid times split the step; a split IMU sample is taken pro
    rata, the rest of its delta-v rotated into the body axes at the split (a sample's delta-v
    is expressed in the axes of its start), so that the pieces sum to the sample's increment.
Speed
    Per covariance step the IMU samples are integrated in one float loop and the covariance
    takes one compiled step (:func:`lunarsim.nav.kernels.propagate_covariance`). Updates are
    compiled too: the generic one (:func:`~lunarsim.nav.kernels.sparse_update`: star tracker,
    altimeter, position fix), the tight crater batch of an image (prediction, per-point gates,
    data snooping, Gauss-Newton iterations, batch gate: :func:`~lunarsim.nav.kernels.crater_los_batch`)
    and the epipolar update (:func:`~lunarsim.nav.kernels.epipolar_batch`). They use only the
    Jacobian's c non-zero columns: S is solved for ``[r, H_c]`` and the Joseph posterior is
    formed as ``P - A - A' + B`` with ``A = P_c (G' H_c) P_c'``, ``B = P_c (G' S G) P_c'``
    (``G = S^-1 H_c``; n^2 c work instead of n^2 m). ``compiled = False`` (``run_filter(...,
    compiled=False)``) runs the numpy reference of all of them
    (:func:`~lunarsim.nav.imu_propagation.discrete_transition`, :meth:`NavigationFilter._los_batch`,
    :func:`lunarsim.nav.updates.epipolar_model`): the same decisions and numbers to rounding
    (tests/nav/test_ekf_kernels.py). Line-of-sight batches stop iterating once converged
    (``los_convergence``). See ``benchmarks/bench_filter.py`` for the timings (step, each
    update, a full descent).
Entry points
    :func:`run_filter` (batch) and :class:`NavigationFilter` (stepping, closed loop).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

from lunarsim.datasets.orbits import MOON_ROTATION_RATE
from lunarsim.errors import bad_value
from lunarsim.frames import MOON, Body

from .filter_config import FilterConfig
from .imu_propagation import (
    _SF_CORRELATION_S,
    ImuErrorLayout,
    discrete_transition,
    integrate_group,
    matrix_from_quat,
    noise_densities,
    quat_from_rotvec,
    quat_mul,
    quat_retract,
    rotvec_from_quat,
)
from .kernels import (
    crater_los_batch,
    epipolar_batch,
    propagate_step,
    sparse_update,
)
from .measurements import (
    AltimeterMeasurement,
    CraterLosMeasurement,
    FeatureMeasurement,
    ImuBlock,
    PositionFixMeasurement,
    StarTrackerMeasurement,
    available_at,
)
from .updates import (
    altimeter_model,
    epipolar_model,
    feature_point_model,
    inertial_from_pf,
    los_model,
    position_fix_model,
    repeated_tie_noise,
    star_tracker_model,
)

__all__ = ["FilterConfig", "InitialState", "FilterResult", "run_filter", "kalman_update", "NavigationFilter"]

log = logging.getLogger(__name__)

#: time tolerance [s] when comparing measurement and filter times
_T_EPS = 1e-9
#: data snooping stops at this many points (fewer cannot outvote an outlier)
_TIE_SATURATION = 1e6  # crater_map_tie = repeated: effective / white noise beyond which a point is left out
_MIN_SNOOP = 3


@dataclass
class InitialState:
    """Initial estimate at time ``t`` [s]; ``cov`` (15, 15) in the order [dtheta, dp, dv, dbg, dba]
    (the optional IMU error states, ``FilterConfig.imu_error_states``, then start at
    ``imu_errors`` (default 0) with the diagonal prior of the IMU spec), or (15 + n, 15 + n)
    including them (order: :class:`lunarsim.nav.imu_propagation.ImuErrorLayout`). With
    ``bias_gauss_markov`` and a (15, 15) ``cov``, ``gyro_bias`` / ``accel_bias`` and their
    covariance are the estimate of the *total* bias, its error independent of the Gauss-Markov
    values (which start at 0 +- the bias instability): the turn-on states get that error minus
    the Gauss-Markov one (covariance P + sigma^2, cross-covariance -sigma^2)."""

    t: float
    q_inertial_from_body: NDArray[np.float64]
    position_i: NDArray[np.float64]
    velocity_i: NDArray[np.float64]
    gyro_bias: NDArray[np.float64]
    accel_bias: NDArray[np.float64]
    cov: NDArray[np.float64]
    imu_errors: NDArray[np.float64] | None = None


@dataclass
class FilterResult:
    """Estimates at the output times (every propagation step, or ``record_times``).

    ``updates``: one dict per measurement record: ``t``, ``t_available``, ``kind``
    (``star_tracker``, ``altimeter``, ``crater``, ``relative``), ``model`` (``tight``,
    ``loose``, the relative mode...), ``dof``, ``nis`` (NaN when not computed), ``accepted``,
    ``gate`` (chi-square threshold for ``dof``), ``status`` (``accepted``, ``gated``,
    ``disabled``, ``no_prediction``, ``too_old``, ``initialised``, ``invalid`` (a NaN altimeter
    range: no return)) and, for multi-point
    records, ``n_obs`` / ``n_used``.

    ``imu_errors`` (M, n) and ``imu_error_cov`` (M, n, n): the optional IMU error states
    (``imu_error_labels`` (n,), column ranges per block in ``imu_error_blocks``: e.g.
    ``gyro_scale_factor``, ``accel_misalignment``); n = 0 without them.
    """

    t: NDArray[np.float64]
    q_inertial_from_body: NDArray[np.float64]
    position_i: NDArray[np.float64]
    velocity_i: NDArray[np.float64]
    gyro_bias: NDArray[np.float64]
    accel_bias: NDArray[np.float64]
    cov: NDArray[np.float64]
    updates: list[dict] = field(default_factory=list)
    imu_errors: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0)))
    imu_error_cov: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 0, 0)))
    imu_error_labels: list[str] = field(default_factory=list)
    imu_error_blocks: dict[str, slice] = field(default_factory=dict)


# ----------------------------------------------------------------------------- generic update


class _Gates:
    """chi2.ppf(p, dof), cached (scipy's ppf costs ~50 us a call)."""

    def __init__(self, probability: float):
        from scipy.stats import chi2

        self._chi2, self.p, self._cache = chi2, probability, {}

    def __call__(self, dof: int) -> float:
        g = self._cache.get(dof)
        if g is None:
            g = self._cache[dof] = float(self._chi2.ppf(self.p, dof))
        return g


def kalman_update(
    p: NDArray, r: NDArray, h: NDArray, rm: NDArray, gate: float = math.inf, *, consider_from: int | None = None,
) -> tuple[NDArray | None, NDArray, float]:
    """One linear(ised) Kalman update in Joseph form with innovation gating.

    With ``consider_from = k`` the states k: are *consider* states (Schmidt-Kalman): their
    gain rows are zero, so they are not corrected and their covariance does not shrink, while
    their cross-covariances with the other states are kept exact (Joseph form holds for any
    gain).

    Parameters
    ----------
    p : (n, n) prior covariance.
    r : (m,) innovation z - h(x).
    h : (m, n) measurement Jacobian.
    rm : (m, m) measurement noise covariance.
    gate : NIS threshold; above it the update is rejected.

    Returns
    -------
    dx : (n,) correction, or None when gated.
    p_post : (n, n) posterior covariance (the prior when gated).
    nis : float, ``r' S^-1 r``.
    """
    g = _gain(p, r, h, rm, consider_from)
    if g is None:
        return None, p, math.nan
    dx, nis, k, ph, s = g
    if not 0.0 <= nis <= gate:
        return None, p, nis
    return dx, _posterior(p, k, ph, s), nis


def _gain(p, r, h, rm, consider_from):
    """(dx, nis, K, P H', S) of one update (None: singular S); consider rows of K zeroed."""
    ph = p @ h.T
    s = h @ ph + rm
    try:
        s_inv = np.linalg.inv(s)
    except np.linalg.LinAlgError:
        return None
    w = s_inv @ r
    nis = float(r @ w)
    if consider_from is None:
        return ph @ w, nis, ph @ s_inv, ph, s
    k = ph @ s_inv
    k[consider_from:] = 0.0
    return k @ r, nis, k, ph, s


def _posterior(p, k, ph, s):
    """Joseph form (I - KH) P (I - KH)' + K R K', expanded: P - A - A' + K S K' with A = K H P."""
    a = k @ ph.T
    p_post = p - a - a.T + k @ s @ k.T
    return 0.5 * (p_post + p_post.T)


# ----------------------------------------------------------------------------- state


@dataclass
class _State:
    t: float
    q: NDArray
    p: NDArray
    v: NDArray
    bg: NDArray
    ba: NDArray
    cov: NDArray
    feat_ids: list = field(default_factory=list)  # augmentation: slot order
    feat_x_pf: NDArray = field(default_factory=lambda: np.zeros((0, 3)))
    clone: dict | None = None  # epipolar: t, q, p, ids, uv (state columns nc:nc+6)
    pseudo: dict = field(default_factory=dict)  # pseudo-absolute (inflate): id -> (x_pf, cov_pf)
    feat_consider: bool = False  # feature points are Schmidt consider states (pseudo-absolute)
    xi: NDArray = field(default_factory=lambda: np.zeros(0))  # optional IMU error states (columns 15:nc)
    nc: int = 15  # core size: 15 + len(xi)
    tie_count: dict = field(default_factory=dict)  # crater id -> accepted observations (crater_map_tie)

    def copy(self) -> _State:
        return _State(
            self.t, self.q.copy(), self.p.copy(), self.v.copy(), self.bg.copy(), self.ba.copy(),
            self.cov.copy(), list(self.feat_ids), self.feat_x_pf.copy(),
            None if self.clone is None else dict(self.clone), dict(self.pseudo), self.feat_consider,
            self.xi.copy(), self.nc, dict(self.tie_count),
        )

    def inject(self, dx: NDArray) -> None:
        nc = self.nc
        self.q = quat_retract(self.q, dx[0:3])
        self.p = self.p + dx[3:6]
        self.v = self.v + dx[6:9]
        self.bg = self.bg + dx[9:12]
        self.ba = self.ba + dx[12:15]
        if nc > 15:
            self.xi = self.xi + dx[15:nc]
        if self.clone is not None and len(dx) >= nc + 6:
            c = self.clone
            c["q"] = quat_retract(c["q"], dx[nc:nc + 3])
            c["p"] = c["p"] + dx[nc + 3:nc + 6]
        if self.feat_ids:
            self.feat_x_pf = self.feat_x_pf + dx[nc:].reshape(-1, 3)


# ----------------------------------------------------------------------------- IMU stream


class _ImuStream:
    """IMU increments with sample intervals ``(t_start[k], t_end[k]]``.

    A partial sample (a measurement time inside a sample: pre-summed increments, e.g. the
    behavioural Monte Carlo's 1 s steps) is taken with the rate varying linearly within the
    sample, its slope from the neighbouring samples' mean rates: the part over the fraction
    ``[0, x]`` of sample k is ``x inc_k + c_k (x^2 - x)``, ``c_k = slope_k dt_k^2 / 2`` (the
    pieces of a sample still sum to its increment). Pro rata (constant rate) would be off by
    ``alpha dt^2 x (1 - x) / 2`` under an angular (or thrust) acceleration alpha: ~17 arcsec
    at x = 0.16 of a 1 s step during the reference landing's pitch-over, a deterministic
    attitude error at every star-tracker epoch that the filter does not model."""

    def __init__(self, imu: ImuBlock):
        t = np.asarray(imu.t, float)
        self.t_end = t
        self.t_start = np.r_[t[0] - (t[1] - t[0]), t[:-1]]
        dt = self.t_end - self.t_start
        g, a = np.asarray(imu.gyro, float), np.asarray(imu.accel, float)
        if imu.output == "rates":
            g, a = g * dt[:, None], a * dt[:, None]
        self.dtheta, self.dv, self.dt = g, a, dt
        self.curve_g, self.curve_a = _rate_curvature(g, dt), _rate_curvature(a, dt)

    def slice(self, ta: float, tb: float, bg: NDArray, ba: NDArray):
        """Bias-corrected increments covering (ta, tb]: dtheta, dv (K, 3), durations (K,).

        Sample boundaries within 1 ns of ta / tb count as equal (slivers are dropped)."""
        i0 = int(np.searchsorted(self.t_end, ta + _T_EPS, side="right"))
        i1 = int(np.searchsorted(self.t_start, tb - _T_EPS, side="left"))
        if i1 <= i0:
            return _EMPTY3, _EMPTY3, _EMPTY1
        dth, dvv = self.dtheta[i0:i1], self.dv[i0:i1]
        if self.t_start[i0] >= ta - _T_EPS and self.t_end[i1 - 1] <= tb + _T_EPS:  # whole samples
            d = self.dt[i0:i1]
            return dth - bg * d[:, None], dvv - ba * d[:, None], d
        ts, dts = self.t_start[i0:i1], self.dt[i0:i1]
        lo = np.maximum(ts, ta)
        hi = np.minimum(self.t_end[i0:i1], tb)
        d = hi - lo
        done = (lo - ts) / dts  # fraction of a sample before ta (already integrated)
        upto = (hi - ts) / dts
        w = (upto - done)[:, None]
        bend = ((upto * upto - upto) - (done * done - done))[:, None]  # the linear-rate term
        cg, ca = self.curve_g[i0:i1], self.curve_a[i0:i1]
        dv_part = dvv * w + ca * bend
        for j in np.flatnonzero(done > 1e-12):
            # a sample's delta-v is in the body axes of the sample's start; the rest of a split
            # sample starts at ta, rotated by the part already integrated: so that the pieces
            # sum to the sample's increment (else a rotating, thrusting body gains
            # |dtheta| |dv| w (1 - w) per split sample, a velocity bias)
            x = done[j]
            dv_part[j] = _rotate_back(dv_part[j], dth[j] * x + cg[j] * (x * x - x) - bg * dts[j] * x)
        dth_part = dth * w + cg * bend - bg * d[:, None]
        for j in np.flatnonzero(w[:, 0] < 1.0 - 1e-12):
            # the rotation over the piece is exp(F(lo))' exp(F(hi)), F(x) = x G + c (x^2 - x) the
            # rotation vector up to x (G the bias-corrected increment): the pieces of a sample
            # compose to exp(G) exactly (F is not along G: their rotation vectors do not add)
            big_g = dth[j] - bg * dts[j]
            f_lo = big_g * done[j] + cg[j] * (done[j] * done[j] - done[j])
            f_hi = big_g * upto[j] + cg[j] * (upto[j] * upto[j] - upto[j])
            dq = quat_mul(quat_from_rotvec(f_lo) * _CONJ, quat_from_rotvec(f_hi))
            dth_part[j] = rotvec_from_quat(dq)
        return dth_part, dv_part - ba * d[:, None], d


def _rate_curvature(inc: NDArray, dt: NDArray) -> NDArray[np.float64]:
    """``c_k = slope_k dt_k^2 / 2`` (K, 3) of increments ``inc`` (K, 3) over durations dt (K,):
    the slope of the rate at sample k from the mean rates of its neighbours (central; one-sided
    at the ends; 0 with a single sample)."""
    n = len(dt)
    if n < 2:
        return np.zeros_like(inc)
    rate = inc / dt[:, None]
    mid = np.cumsum(dt) - 0.5 * dt
    slope = np.empty_like(inc)
    slope[1:-1] = (rate[2:] - rate[:-2]) / (mid[2:] - mid[:-2])[:, None]
    slope[0] = (rate[1] - rate[0]) / (mid[1] - mid[0])
    slope[-1] = (rate[-1] - rate[-2]) / (mid[-1] - mid[-2])
    return 0.5 * slope * (dt * dt)[:, None]


def _rotate_back(u: NDArray, phi: NDArray) -> NDArray[np.float64]:
    """``exp(phi)' u``: vector u (3,) in the axes rotated by the rotation vector phi (3,)."""
    th = math.sqrt(float(phi @ phi))
    if th < 1e-15:
        return u.copy()
    k = phi / th
    c, s = math.cos(th), math.sin(th)
    kxu = np.array([k[1] * u[2] - k[2] * u[1], k[2] * u[0] - k[0] * u[2], k[0] * u[1] - k[1] * u[0]])
    return u * c - kxu * s + k * (float(k @ u) * (1.0 - c))


_EMPTY3, _EMPTY1, _I3, _NO_U = np.zeros((0, 3)), np.zeros(0), np.eye(3), np.zeros((3, 0))
_CONJ = np.array([-1.0, -1.0, -1.0, 1.0])


# ----------------------------------------------------------------------------- the filter


class NavigationFilter:
    """The filter as a stepping object (what :func:`run_filter` drives; closed-loop users such
    as :mod:`lunarsim.nav.navigate` drive it themselves, frame by frame).

    Parameters are those of :func:`run_filter` (positional in this order: init, imu, config,
    imu_config, camera, raycast, phase_at, j2, body, record_times), already validated.

    Use: ``advance(t)`` propagates to t (outputs at the record times); ``process(m, seq)``
    applies a measurement taken at the current time; ``process_delayed(m, seq)`` one taken
    earlier (needs ``enable_history()`` before the first step, or ``history = [state.copy()]``);
    ``prune()`` drops history older than ``max_delay_s``; ``state`` is the current
    :class:`_State` (``q``, ``p``, ``v``, ``bg``, ``ba``, ``cov``, ``t``); ``result()``.
    """

    def __init__(self, init, imu, config, imu_config, camera=None, raycast=None, phase_at=None, j2=False,
                 body=MOON, record_times=None):
        self.cfg, self.camera, self.phase_at, self.j2, self.body = config, camera, phase_at, j2, body
        self.normal = config.altimeter_normal
        if raycast is None:
            from lunarsim.datasets.navsensors import sphere_raycaster

            raycast = sphere_raycaster(body.radius_m)
            if self.normal == "auto":
                self.normal = "sphere"
        elif self.normal == "auto":
            self.normal = "rays"
        self.raycast = raycast
        self.imu = _ImuStream(imu)
        self.t_end = float(self.imu.t_end[-1])
        self.gates = _Gates(config.gate_probability)
        self.densities = noise_densities(imu_config)
        self.layout = lay = ImuErrorLayout(config.imu_error_states)
        #: Gauss-Markov bias states: the core biases are the turn-on constants
        self.split_bias = "bias_gauss_markov" in lay.states
        gm = config.bias_model == "gauss_markov" and not self.split_bias
        self.tau_g = imu_config.gyro_bias_correlation_s if gm else None
        self.tau_a = imu_config.accel_bias_correlation_s if gm else None
        if self.split_bias:
            self.densities[9:15] = 0.0
            self.gm_tau = (imu_config.gyro_bias_correlation_s, imu_config.accel_bias_correlation_s)
            self.gm_sl = (lay.blocks["gyro_bias_gauss_markov"], lay.blocks["accel_bias_gauss_markov"])
            jm = np.zeros((15, 15 + lay.n))  # core error -> core error with the total bias
            jm[:, :15] = np.eye(15)
            for r0, sl in ((9, self.gm_sl[0]), (12, self.gm_sl[1])):
                jm[r0 + np.arange(3), 15 + sl.start + np.arange(3)] = 1.0
            self._total_bias = jm
            self._gm_cols = 15 + np.r_[np.arange(lay.n)[self.gm_sl[0]], np.arange(lay.n)[self.gm_sl[1]]]
        self.decay, q_x = lay.gauss_markov(imu_config)
        self._corr_key, self._corr = None, None  # (I + E)^-1 of the current xi
        #: compiled kernels for the covariance step, the generic update and the tight crater batch
        #: (:mod:`lunarsim.nav.kernels`); False: the numpy reference (discrete_transition, _los_batch)
        self.compiled = True
        self._gate_arr = np.zeros(0)
        self._c_cb = None if camera is None else np.ascontiguousarray(camera.body_from_cam_matrix.T)
        self._bfc = None if camera is None else np.ascontiguousarray(camera.body_from_cam_matrix)
        self._scatter = tuple(np.array(lay._scatter[k], np.int64).reshape(3, -1) for k in ("gyro", "accel"))
        self.qc = np.r_[self.densities, q_x]
        self.q_x = q_x
        self.nc = nc = 15 + lay.n
        #: the scale-factor / misalignment states (first in xi)
        self.n_matrix = 6 * ("scale_factor" in lay.states) + 12 * ("misalignment" in lay.states)
        k = config.scale_factor_inflation
        sf, mis = "scale_factor" in lay.states, "misalignment" in lay.states  # modelled: not inflated
        self.sf_g = k * 1e-6 * math.hypot(0.0 if sf else imu_config.gyro_scale_factor_ppm,
                                          0.0 if mis else imu_config.gyro_misalignment_urad)
        self.sf_a = k * 1e-6 * math.hypot(0.0 if sf else imu_config.accel_scale_factor_ppm,
                                          0.0 if mis else imu_config.accel_misalignment_urad)
        cov0 = np.asarray(init.cov, float)
        if len(cov0) == 15 and nc > 15:
            cov0 = np.zeros((nc, nc))
            cov0[:15, :15] = init.cov
            cov0[15:, 15:] = np.diag(lay.prior_sigma(imu_config) ** 2)
            if self.split_bias:
                # The given bias and its covariance are the total's (turn-on + Gauss-Markov), an
                # estimate whose error e is independent of the Gauss-Markov value g0 ~ N(0, sigma^2)
                # (the Gauss-Markov estimates start at 0): the Gauss-Markov error is g0 and the
                # turn-on error e - g0, so cov(turn-on) = P + sigma^2 I, cov(turn-on, GM) = -sigma^2 I,
                # cov(GM) = sigma^2 I and the total keeps P, for any P (also P < sigma^2).
                for i, sig in enumerate((imu_config.gyro_bias_instability, imu_config.accel_bias_instability)):
                    j = np.arange(9 + 3 * i, 12 + 3 * i)
                    g = self._gm_cols[3 * i:3 * i + 3]
                    cov0[j, j] += sig**2
                    cov0[j, g] = cov0[g, j] = -sig**2
        xi0 = np.zeros(lay.n) if init.imu_errors is None else np.asarray(init.imu_errors, float).copy()
        self.state = _State(
            float(init.t), np.asarray(init.q_inertial_from_body, float) / np.linalg.norm(init.q_inertial_from_body),
            np.asarray(init.position_i, float).copy(), np.asarray(init.velocity_i, float).copy(),
            np.asarray(init.gyro_bias, float).copy(), np.asarray(init.accel_bias, float).copy(),
            cov0.copy(), xi=xi0, nc=nc,
        )
        dt = config.propagation_dt_s
        n = int(math.floor((self.t_end - init.t) / dt + 1e-9))
        grid = init.t + dt * np.arange(n + 1)
        if self.t_end - grid[-1] > _T_EPS:
            grid = np.r_[grid, self.t_end]
        if record_times is None:
            rec = grid
        else:
            rec = np.asarray(record_times, float)
            if rec.ndim != 1 or not np.all(np.isfinite(rec)) or np.any(np.diff(rec) <= 0):
                raise bad_value("record_times", record_times, "a 1-D increasing array of finite times [s]")
            if len(rec) and (rec[0] < init.t - _T_EPS or rec[-1] > self.t_end + _T_EPS):
                raise bad_value("record_times", (rec[0], rec[-1]), f"times within [{init.t}, {self.t_end}] s")
        self.bounds = np.union1d(grid, rec)
        self.rec_index = np.full(len(self.bounds), -1)
        self.rec_index[np.searchsorted(self.bounds, rec)] = np.arange(len(rec))
        m = len(rec)
        self.out = dict(
            t=rec.copy(), q=np.full((m, 4), np.nan), p=np.full((m, 3), np.nan), v=np.full((m, 3), np.nan),
            bg=np.full((m, 3), np.nan), ba=np.full((m, 3), np.nan), cov=np.full((m, 15, 15), np.nan),
            xi=np.full((m, lay.n), np.nan), cov_xi=np.full((m, lay.n, lay.n), np.nan),
        )
        self.updates: list[dict] = []
        self.replaying = False
        self.history: list[_State] | None = None
        self.applied: list[tuple[float, int, object]] = []
        self._record_if_bound(self.state.t)

    def enable_history(self) -> None:
        """Keep snapshots for late measurements (:meth:`process_delayed`)."""
        if self.history is None:
            self.history = [self.state.copy()]

    # -- propagation -----------------------------------------------------------------------

    def _record_if_bound(self, t: float) -> None:
        i = int(np.searchsorted(self.bounds, t - _T_EPS))
        if i >= len(self.bounds) or abs(self.bounds[i] - t) > _T_EPS:
            return
        if self.history is not None:
            self.history.append(self.state.copy())
        j = self.rec_index[i]
        if j >= 0 and not self.replaying:
            s, o = self.state, self.out
            o["q"][j], o["p"][j], o["v"][j], o["bg"][j], o["ba"][j] = s.q, s.p, s.v, s.bg, s.ba
            o["cov"][j] = s.cov[:15, :15]
            if self.split_bias:  # the total bias (turn-on + Gauss-Markov) and its covariance
                gg, ga = self.layout.bias_parts(s.xi)
                o["bg"][j], o["ba"][j] = s.bg + gg, s.ba + ga
                # J P J' with J = [I | bias rows += Gauss-Markov columns]: as index sums (the same
                # two-term sums as the product with the 0/1 matrix self._total_bias)
                g, c = self._gm_cols, s.cov
                jc = c[:15, :s.nc].copy()
                jc[9:15] += c[g, :s.nc]
                tot = jc[:, :15].copy()
                tot[:, 9:15] += jc[:, g]
                o["cov"][j] = tot
            if s.nc > 15:
                o["xi"][j] = s.xi
                o["cov_xi"][j] = s.cov[15:s.nc, 15:s.nc]

    def advance(self, t_target: float) -> None:
        """Propagate to ``t_target`` in covariance steps ending at the output grid."""
        t_target = min(t_target, self.t_end)
        while self.state.t < t_target - _T_EPS:
            i = int(np.searchsorted(self.bounds, self.state.t + _T_EPS, side="right"))
            tb = self.bounds[i] if i < len(self.bounds) else self.t_end
            tt = min(tb, t_target)
            self._step(tt)
            self._record_if_bound(tt)

    def _step(self, tb: float) -> None:
        s = self.state
        if self.split_bias:
            gg, ga = self.layout.bias_parts(s.xi)
            dth, dv, d = self.imu.slice(s.t, tb, s.bg + gg, s.ba + ga)
        else:
            dth, dv, d = self.imu.slice(s.t, tb, s.bg, s.ba)
        big_t = tb - s.t
        if len(d) == 0:
            s.t = tb
            return
        nc = s.nc
        if self.n_matrix:  # (I + E)^-1 (measured - bias dt), cached while the matrix states are unchanged
            xm = s.xi[:self.n_matrix]
            if self._corr_key is None or not np.array_equal(xm, self._corr_key):
                eg, ea = self.layout.matrices(s.xi)
                # (I + E)^-1 = I - E + E^2 - ...: |E| ~ 1e-4, the E^3 term is ~1e-12 relative
                self._corr = ((_I3 - eg + eg @ eg).T, (_I3 - ea + ea @ ea).T)
                self._corr_key = xm.copy()
            dth = dth @ self._corr[0]
            dv = dv @ self._corr[1]
        if self.compiled:  # kernels.propagate_step: the same operations in one compiled call
            s.q, s.p, s.v, s.cov = propagate_step(
                s.cov, nc, s.q, s.p, s.v, np.ascontiguousarray(dth), np.ascontiguousarray(dv), d, self.body.gm_m3_s2,
                self.body.j2, self.body.radius_m, bool(self.j2), self.qc, self.sf_g, self.sf_a, _SF_CORRELATION_S,
                0.0 if self.tau_g is None else 1.0 / self.tau_g, 0.0 if self.tau_a is None else 1.0 / self.tau_a,
                self._scatter[0], self._scatter[1], self.decay, big_t)
        else:
            self._step_numpy(dth, dv, d, big_t)
        if self.tau_g is not None:
            s.bg = s.bg * math.exp(-big_t / self.tau_g)
            s.ba = s.ba * math.exp(-big_t / self.tau_a)
        if self.split_bias:  # the Gauss-Markov estimates decay (a new array: the correction cache key)
            xi = s.xi.copy()
            for sl, tau in zip(self.gm_sl, self.gm_tau, strict=True):
                xi[sl] *= math.exp(-big_t / tau)
            s.xi = xi
        s.t = tb

    def _step_numpy(self, dth, dv, d, big_t) -> None:
        """The numpy reference of :func:`lunarsim.nav.kernels.propagate_step` (nominal state and
        covariance over one step of corrected increments)."""
        s, nc = self.state, self.state.nc
        q0 = s.q
        s.q, p1, s.v = integrate_group(s.q, s.p, s.v, dth, dv, d, body=self.body, j2=self.j2)
        qm = q0 + s.q if q0 @ s.q >= 0 else q0 - s.q
        r_mid = matrix_from_quat(qm * (1.0 / math.sqrt(qm @ qm)))
        inv_t = 1.0 / big_t
        w_b, f_b = dth.sum(0) * inv_t, dv.sum(0) * inv_t
        u_g, u_a = self.layout.input_jacobians(w_b, f_b) if nc > 15 else (_NO_U, _NO_U)
        p_mid = 0.5 * (s.p + p1)
        s.p = p1
        phi, qd = discrete_transition(
            r_mid, w_b, f_b, p_mid, big_t, self.densities, tau_g=self.tau_g, tau_a=self.tau_a,
            sf_g=self.sf_g, sf_a=self.sf_a, body=self.body, u_g=u_g if nc > 15 else None,
            u_a=u_a if nc > 15 else None, decay=self.decay, q_extra=self.q_x,
        )
        c = s.cov
        if len(c) == nc:
            c = phi @ c @ phi.T + qd
        else:
            c = c.copy()
            c[:nc, :nc] = phi @ c[:nc, :nc] @ phi.T + qd
            c[:nc, nc:] = phi @ c[:nc, nc:]
            c[nc:, :nc] = c[:nc, nc:].T
        s.cov = 0.5 * (c + c.T)

    # -- measurements ----------------------------------------------------------------------

    def _log(self, m, kind, model, status, dof=0, nis=math.nan, **extra):
        if self.replaying:
            return
        entry = dict(
            t=float(m.t), t_available=float(available_at(m)), kind=kind, model=model, dof=int(dof),
            nis=float(nis), accepted=status in ("accepted", "initialised"),
            gate=self.gates(dof) if dof else math.nan, status=status,
        )
        entry.update(extra)
        self.updates.append(entry)

    def _update(self, r, h, rm, cols=None) -> tuple[bool, float]:
        """:func:`kalman_update` with ``h`` (m, c), c <= n: the first c columns (the others
        zero), or with ``cols`` the columns of ``h``'s; only H's non-zero columns enter
        ``P H'`` (same result, less work)."""
        gate = self.gates(len(r))
        p = self.state.cov
        consider = self.nc if self.state.feat_ids and self.state.feat_consider else None
        if cols is None:
            cols = np.flatnonzero(np.any(h != 0.0, axis=0))
            hc = h[:, cols]
        else:
            hc = h
        if self.compiled:  # kernels.sparse_update: the same update in one compiled call
            status, nis, cov, dx = sparse_update(
                p, np.asarray(cols, np.int64), np.ascontiguousarray(hc, dtype=float),
                np.ascontiguousarray(rm, dtype=float), np.ascontiguousarray(r, dtype=float), gate,
                -1 if consider is None else consider)
            if status:
                return False, (math.nan if status == 2 else nis)
            self.state.cov = cov
            self.state.inject(dx)
            return True, nis
        ph = p[:, cols] @ hc.T
        sm = hc @ ph[cols] + rm
        try:
            s_inv = np.linalg.inv(sm)
        except np.linalg.LinAlgError:
            return False, math.nan
        nis = float(r @ s_inv @ r)
        if not 0.0 <= nis <= gate:
            return False, nis
        k = ph @ s_inv
        if consider is not None:
            k[consider:] = 0.0
        self.state.cov = _posterior(p, k, ph, sm)
        self.state.inject(k @ r)
        return True, nis

    def _full_h(self, h_core: NDArray) -> NDArray:
        return h_core  # _update takes the leading columns

    def process(self, m, seq: int) -> None:
        """Apply a measurement taken at the current state time (or now, if delayed)."""
        kind, model = _kind_of(m, self.cfg)
        if model == "off" or not self._enabled(kind, m.t):
            self._log(m, kind, model, "disabled")
            return
        if self.history is not None:
            self.applied.append((float(m.t), seq, m))
        getattr(self, f"_apply_{kind}")(m, model)

    def _enabled(self, kind: str, t: float) -> bool:
        table = self.cfg.sensors_by_phase
        if not table or self.phase_at is None:
            return True
        kinds = table.get(self.phase_at(t))
        return kinds is None or kind in kinds

    def _apply_star_tracker(self, m, model):
        r, h, rm = star_tracker_model(self.state.q, m.q_inertial_from_body, m.cov_body)
        ok, nis = self._update(r, self._full_h(h), rm)
        self._log(m, "star_tracker", model, "accepted" if ok else "gated", 3, nis)

    def _apply_altimeter(self, m, model):
        s = self.state
        if math.isnan(m.range_m):
            self._log(m, "altimeter", model, "invalid")
            return
        lin = altimeter_model(
            s.q, s.p, s.t, m.range_m, m.sigma_m, m.boresight_body, self.raycast,
            normal=self.normal, offset_rad=self.cfg.altimeter_normal_offset_rad,
        )
        if lin is None:
            self._log(m, "altimeter", model, "no_prediction")
            return
        r, h, rm = lin
        ok, nis = self._update(r, self._full_h(h), rm)
        self._log(m, "altimeter", model, "accepted" if ok else "gated", 1, nis)

    def _apply_crater(self, m, model):
        """Crater update: loose (position fix) or tight (one line of sight per crater).

        Tight, ``crater_map_tie = "repeated"``: a crater's catalog error is the same in every
        image while the pixel noise is white; the k-th accepted observation of a crater id gets
        the effective noise :func:`lunarsim.nav.updates.repeated_tie_noise` ``R_k = (k A +
        B)((k-1) A + B) / b`` (A = sigma_l^2 J J' the landmark part in pixels, J = d uv / d
        landmark of the current image; B = sigma_px^2 I), so that the white updates of k
        observations carry the information of their exact batch (the landmark error counted
        once). It ignores the process noise between the images (slightly conservative) and
        the geometry's change (J of the current image). k counts this run's accepted
        observations of the id (``crater_id < 0``: unknown, always k = 1); the count lives in
        the state (restored with it on a delayed replay).
        """
        if model == "loose":
            r, h, rm = position_fix_model(self.state.p, self.state.t, m.position_pf, m.cov_pf)
            ok, nis = self._update(r, self._full_h(h), rm)
            self._log(m, "crater", model, "accepted" if ok else "gated", 3, nis)
            return
        s = self.state
        if len(np.asarray(m.uv).reshape(-1, 2)) == 0:
            self._log(m, "crater", model, "no_prediction", n_obs=0, n_used=0)
            return
        mi = inertial_from_pf(s.t)
        lm_i = np.asarray(m.landmark_pf, float) @ mi.T
        b_px2 = np.asarray(m.sigma_px, float) ** 2
        sig_px2 = b_px2[:, None, None] * np.eye(2)
        sig_l2 = np.asarray(m.landmark_sigma_m, float)[:, None, None] ** 2
        cam = self.camera
        ids = np.asarray(m.crater_id, np.int64).reshape(-1)
        repeated = self.cfg.crater_map_tie == "repeated"
        uv_meas = np.asarray(m.uv, float).reshape(-1, 2)
        if repeated:
            cnt = s.tie_count
            k_obs = np.array([cnt.get(int(i), 0) + 1 if i >= 0 else 1 for i in ids], float)
            repeated = bool(np.any(k_obs > 1))
            b_safe = np.maximum(b_px2, 1e-12)
        if repeated:
            # an observation whose effective noise exceeds _TIE_SATURATION x its white noise
            # carries no information worth the conditioning of S: left out (a crater seen
            # in very many images; near touchdown J, and with it A, grows without bound)
            # landmark part per axis ~ (sigma_l f / depth)^2 (the on-axis projection)
            axis_i = matrix_from_quat(s.q) @ cam.body_from_cam_matrix[:, 2]
            depth = np.maximum((lm_i - s.p) @ axis_i, 1e-3)
            a0 = sig_l2[:, 0, 0] * (cam.fx / depth) ** 2
            ratio = (k_obs * a0 + b_safe) * ((k_obs - 1.0) * a0 + b_safe) / (b_safe * (a0 + b_safe))
            keep = (k_obs <= 1.0) | (ratio < _TIE_SATURATION)
            if not keep.all():
                lm_i, uv_meas, sig_px2, sig_l2 = lm_i[keep], uv_meas[keep], sig_px2[keep], sig_l2[keep]
                ids, k_obs, b_safe = ids[keep], k_obs[keep], b_safe[keep]
                if len(ids) == 0:
                    self._log(m, "crater", model, "saturated", n_obs=int(len(keep)), n_used=0)
                    return

        if self.compiled:  # the same update in one compiled call (kernels.crater_los_batch)
            used = self._crater_compiled(m, model, lm_i, uv_meas, b_safe if repeated else b_px2, sig_l2,
                                         k_obs if repeated else np.ones(len(lm_i)), repeated)
        else:
            used = self._los_batch(m, "crater", model, self._crater_predict(lm_i, uv_meas, sig_px2, sig_l2, repeated,
                                                                            b_safe if repeated else None,
                                                                            k_obs if repeated else None))
        if used is not None and self.cfg.crater_map_tie == "repeated":
            cnt = s.tie_count
            for i in ids[used]:
                if i >= 0:
                    cnt[int(i)] = cnt.get(int(i), 0) + 1

    def _crater_predict(self, lm_i, uv_meas, sig_px2, sig_l2, repeated, b_safe, k_obs):
        """The crater prediction of :meth:`_los_batch` (the numpy reference path)."""
        cam = self.camera

        def predict(q, p, _feat):
            uv_hat, jth, jp, jl, z = los_model(q, p, lm_i, cam)
            a = sig_l2 * (jl @ jl.transpose(0, 2, 1))
            if repeated:
                rn = repeated_tie_noise(a, b_safe, k_obs)
            else:
                rn = sig_px2 + a
            return uv_meas - uv_hat, jth, jp, rn, z, None, None

        return predict

    def _gate_table(self, dof_max: int) -> NDArray:
        """chi-square gates (dof_max + 1,) by dof (index 0 unused), grown and kept."""
        g = self._gate_arr
        if len(g) <= dof_max:
            g = self._gate_arr = np.array([math.nan] + [self.gates(d) for d in range(1, 2 * dof_max + 1)])
        return g

    def _crater_compiled(self, m, model, lm_i, uv_meas, b_px2, sig_l2, k_obs, repeated):
        """:meth:`_los_batch` of the crater prediction as :func:`lunarsim.nav.kernels.crater_los_batch`."""
        s, cam, c = self.state, self.camera, self.cfg
        n_obs = len(lm_i)
        consider = self.nc if s.feat_ids and s.feat_consider else -1
        status, nis, k, n_out, use, cov, dx = crater_los_batch(
            s.cov, s.q, s.p, np.ascontiguousarray(lm_i), np.ascontiguousarray(uv_meas), self._c_cb, cam.fx, cam.fy,
            cam.cx, cam.cy, np.ascontiguousarray(b_px2, dtype=float), np.ascontiguousarray(sig_l2.reshape(-1)),
            np.ascontiguousarray(k_obs, dtype=float), bool(repeated), self._gate_table(2 * n_obs), c.los_iterations,
            c.los_convergence, consider, _MIN_SNOOP)
        if status == 0:
            self._log(m, "crater", model, "gated", 2 * n_obs, math.nan, n_obs=n_obs, n_used=0)
            return None
        ok = status == 1
        if ok:
            s.cov = cov
            s.inject(dx)
        self._log(m, "crater", model, "accepted" if ok else "gated", 2 * k, nis, n_obs=n_obs, n_used=k if ok else 0,
                  n_outliers=n_out)
        return use if ok else None

    @staticmethod
    def _stack(a, idx, rn, n):
        """Block rows (2K, n) of per-point Jacobians a (K, 2, c) at columns idx (K, c), and the
        block-diagonal noise (2K, 2K) of rn (K, 2, 2)."""
        k = len(a)
        h = np.zeros((2 * k, n))
        rows = np.arange(2 * k).reshape(k, 2)
        h[rows[:, :, None], idx[:, None, :]] = a
        rm = np.zeros((2 * k, 2 * k))
        rm[rows[:, :, None], rows[:, None, :]] = rn
        return h, rm

    def _los_batch(self, m, kind, model, predict):
        """Per-point gating, then one iterated (Gauss-Newton) batch update of 2-D pixel residuals.

        ``predict(q, p, feat_x_pf) -> (res (N, 2), j_theta, j_p (N, 2, 3), noise (N, 2, 2),
        depth z (N,), j_feature (N, 2, 3) or None, feature first columns (N,) or None)``,
        evaluated at the prior and again at each iterate (``los_iterations``: the linearised
        innovation about the prior ``z - h(x_i) + H_i dx_i``; its NIS gates the batch).
        Returns the points used (N,) bool when the batch was accepted, else None."""
        s = self.state
        res, jth, jp, rn, z, jf, fcols = predict(s.q, s.p, s.feat_x_pf)
        n_obs = len(res)
        a = np.concatenate([jth, jp], axis=2)  # (N, 2, 6)
        idx = np.broadcast_to(np.arange(6), (n_obs, 6))
        if jf is not None:
            a = np.concatenate([a, jf], axis=2)
            idx = np.c_[idx, fcols[:, None] + np.arange(3)]
        psub = s.cov[idx[:, :, None], idx[:, None, :]]
        sm = a @ psub @ a.transpose(0, 2, 1) + rn
        det = sm[:, 0, 0] * sm[:, 1, 1] - sm[:, 0, 1] * sm[:, 1, 0]
        nis1 = (sm[:, 1, 1] * res[:, 0] ** 2 - 2 * sm[:, 0, 1] * res[:, 0] * res[:, 1] + sm[:, 0, 0] * res[:, 1] ** 2) / det
        use = (z > 0) & (det > 0) & (nis1 <= self.gates(2))
        k = int(use.sum())
        if k == 0:
            self._log(m, kind, model, "gated", 2 * n_obs, math.nan, n_obs=n_obs, n_used=0)
            return None
        n = len(s.cov)
        consider = self.nc if s.feat_ids and s.feat_consider else None
        sparse = jf is None  # every point on the pose columns 0:6 only: P H' from P[:, :6]

        def linearise(a_u, rn_u, idx_u):
            if sparse:
                h = a_u.reshape(-1, 6)
                rows = np.arange(len(h)).reshape(-1, 2)
                rm = np.zeros((len(h), len(h)))
                rm[rows[:, :, None], rows[:, None, :]] = rn_u
                ph = s.cov[:, :6] @ h.T
                return h, rm, ph, h @ ph[:6] + rm
            h, rm = self._stack(a_u, idx_u, rn_u, n)
            ph = s.cov @ h.T
            return h, rm, ph, h @ ph + rm

        h, rm, ph, sm = linearise(a[use], rn[use], idx[use])
        r_lin = res[use].ravel()
        keep, s_inv = self._snoop(r_lin, rm, sm)  # drop jointly inconsistent points
        n_out = k - int(keep.sum())
        if n_out:
            use[np.flatnonzero(use)[~keep]] = False
            rows = np.flatnonzero(np.repeat(keep, 2))
            h, rm, ph, sm, r_lin = h[rows], rm[np.ix_(rows, rows)], ph[:, rows], sm[np.ix_(rows, rows)], r_lin[rows]
        k = int(use.sum())
        idx_u = idx[use]
        dx, last, nis = None, None, math.nan
        sig = np.sqrt(np.maximum(np.diag(s.cov), 1e-300))
        tol = self.cfg.los_convergence
        for it in range(self.cfg.los_iterations):
            if s_inv is None:
                try:
                    s_inv = np.linalg.inv(sm)
                except np.linalg.LinAlgError:
                    break
            w = s_inv @ r_lin
            nis = float(r_lin @ w)
            gain = ph @ s_inv
            if consider is not None:
                gain[consider:] = 0.0
                dx_new = gain @ r_lin
            else:
                dx_new = ph @ w
            last = (gain, ph, sm)
            # converged: the iterate moved by less than tol x the prior sigma of every state
            done = dx is not None and float(np.max(np.abs(dx_new - dx) / sig)) <= tol
            dx = dx_new
            if done or it == self.cfg.los_iterations - 1:
                break
            feat = s.feat_x_pf + dx[self.nc:].reshape(-1, 3) if s.feat_ids else s.feat_x_pf
            res_i, jth_i, jp_i, rn_i, z_i, jf_i, _ = predict(quat_retract(s.q, dx[0:3]), s.p + dx[3:6], feat)
            if np.any(z_i[use] <= 0):
                break
            a_i = np.concatenate([jth_i, jp_i] + ([jf_i] if jf_i is not None else []), axis=2)
            h, rm, ph, sm = linearise(a_i[use], rn_i[use], idx_u)
            r_lin = res_i[use].ravel() + h @ (dx[:6] if sparse else dx)
            s_inv = None
        ok = dx is not None and 0.0 <= nis <= self.gates(2 * k)
        if ok:
            s.cov = _posterior(s.cov, *last)
            s.inject(dx)
        self._log(m, kind, model, "accepted" if ok else "gated", 2 * k, nis, n_obs=n_obs, n_used=k if ok else 0,
                  n_outliers=n_out)
        return use if ok else None

    def _snoop(self, r, rm, sm) -> tuple[NDArray[np.bool_], NDArray | None]:
        """Points kept (K,) after data snooping, and ``S^-1`` of the kept batch (None when not
        computed): while the batch NIS fails its gate (and more than ``_MIN_SNOOP`` points
        remain), drop the point with the largest normalised post-fit residual
        ``e_j' C_jj^-1 e_j`` (e = R S^-1 r, C = R S^-1 R). Catches false matches that pass
        their own gate under a broad prior but contradict the others. ``r`` (2K,) residuals,
        ``rm`` / ``sm`` (2K, 2K) noise and innovation covariances of the batch (the
        sub-batch's are their sub-blocks)."""
        keep = np.ones(len(r) // 2, dtype=bool)
        s_inv = None
        while keep.sum() > _MIN_SNOOP:
            rows = np.flatnonzero(np.repeat(keep, 2))
            all_rows = len(rows) == len(r)
            rr = r if all_rows else r[rows]
            rmm = rm if all_rows else rm[np.ix_(rows, rows)]
            try:
                s_inv = np.linalg.inv(sm if all_rows else sm[np.ix_(rows, rows)])
            except np.linalg.LinAlgError:
                return keep, None
            w_r = s_inv @ rr
            if rr @ w_r <= self.gates(len(rr)):
                break
            e = (rmm @ w_r).reshape(-1, 2)
            c = (rmm @ s_inv @ rmm).reshape(len(e), 2, len(e), 2)
            cj = c[np.arange(len(e)), :, np.arange(len(e)), :]  # (K', 2, 2) diagonal blocks
            w = np.einsum("ki,kij,kj->k", e, np.linalg.inv(cj), e)
            keep[np.flatnonzero(keep)[int(np.argmax(w))]] = False
            s_inv = None
        return keep, s_inv

    # -- relative optical ------------------------------------------------------------------

    def _apply_relative(self, m, model):
        n0 = len(self.updates)
        getattr(self, f"_rel_{model}")(m)
        if len(self.updates) == n0:  # nothing to update or initialise (e.g. no tracks)
            self._log(m, "relative", model, "no_prediction", n_obs=len(np.asarray(m.track_id).reshape(-1)), n_used=0)

    def _feature_init(self, uv):
        s, c = self.state, self.cfg
        return feature_point_model(
            s.q, s.p, s.t, uv, self.camera, self.raycast, normal=self.normal,
            offset_rad=c.altimeter_normal_offset_rad,
        )

    def _rel_pseudo_absolute(self, m):
        if self.cfg.pseudo_absolute_correlation == "schmidt":
            self.state.feat_consider = True
            self._rel_augmentation(m, model="pseudo_absolute")
            return
        s = self.state
        ids = np.asarray(m.track_id)
        uv = np.asarray(m.uv, float).reshape(-1, 2)
        known = np.array([int(i) in s.pseudo for i in ids], dtype=bool)
        if known.any():
            mi = inertial_from_pf(s.t)
            x_i = np.array([s.pseudo[int(i)][0] for i in ids[known]]) @ mi.T
            cov_pf = np.array([s.pseudo[int(i)][1] for i in ids[known]])
            uv_k, cam, sig2 = uv[known], self.camera, m.sigma_px**2 * np.eye(2)[None]

            def predict(q, p, _feat):
                uv_hat, jth, jp, jl, z = los_model(q, p, x_i, cam)
                jl_pf = jl @ mi
                return uv_k - uv_hat, jth, jp, sig2 + jl_pf @ cov_pf @ jl_pf.transpose(0, 2, 1), z, None, None

            self._los_batch(m, "relative", "pseudo_absolute", predict)
        keep = {int(i) for i in ids}
        s.pseudo = {k: v for k, v in s.pseudo.items() if k in keep}
        new = ~known
        if new.any():
            x_pf, jth, jp, juv, jh = self._feature_init(uv[new])
            jx = np.concatenate([jth, jp], axis=2)
            cov = jx @ s.cov[:6, :6] @ jx.transpose(0, 2, 1)
            cov += m.sigma_px**2 * juv @ juv.transpose(0, 2, 1)
            cov += self.cfg.feature_terrain_sigma_m**2 * jh[:, :, None] * jh[:, None, :]
            cov *= self.cfg.pseudo_absolute_inflation
            for i, x, cv in zip(ids[new], x_pf, cov, strict=True):
                if np.all(np.isfinite(x)):
                    s.pseudo[int(i)] = (x, cv)
            if not known.any():
                self._log(m, "relative", "pseudo_absolute", "initialised", n_obs=len(ids), n_used=0)

    def _rel_augmentation(self, m, model: str = "augmentation"):
        s = self.state
        ids = [int(i) for i in np.asarray(m.track_id)]
        uv = np.asarray(m.uv, float).reshape(-1, 2)
        slot = {fid: j for j, fid in enumerate(s.feat_ids)}
        known = np.array([i in slot for i in ids], dtype=bool)
        if known.any():
            mi = inertial_from_pf(s.t)
            sl = np.array([slot[i] for i in np.asarray(ids)[known]])
            uv_k, cam = uv[known], self.camera
            rn = np.broadcast_to(m.sigma_px**2 * np.eye(2), (len(sl), 2, 2))

            def predict(q, p, feat):
                uv_hat, jth, jp, jl, z = los_model(q, p, feat[sl] @ mi.T, cam)
                return uv_k - uv_hat, jth, jp, rn, z, jl @ mi, self.nc + 3 * sl

            self._los_batch(m, "relative", model, predict)
        # drop lost tracks, then add new ones while there is room
        seen = set(ids)
        keep = [j for j, fid in enumerate(s.feat_ids) if fid in seen]
        if len(keep) < len(s.feat_ids):
            nc = self.nc
            cols = np.r_[np.arange(nc), (nc + 3 * np.asarray(keep, int)[:, None] + np.arange(3)).ravel()].astype(int)
            s.cov = s.cov[np.ix_(cols, cols)]
            s.feat_ids = [s.feat_ids[j] for j in keep]
            s.feat_x_pf = s.feat_x_pf[keep]
        room = self.cfg.max_features - len(s.feat_ids)
        new = [j for j, i in enumerate(ids) if i not in slot][:max(room, 0)]
        if new:
            self._augment([ids[j] for j in new], uv[new], m.sigma_px)
            if not known.any():
                self._log(m, "relative", model, "initialised", n_obs=len(ids), n_used=0)

    def _augment(self, ids, uv, sigma_px):
        s = self.state
        x_pf, jth, jp, juv, jh = self._feature_init(uv)
        ok = np.all(np.isfinite(x_pf), axis=1)
        if not ok.any():
            return
        k, n = int(ok.sum()), len(s.cov)
        jx = np.zeros((3 * k, n))
        jx[:, 0:3] = jth[ok].reshape(3 * k, 3)
        jx[:, 3:6] = jp[ok].reshape(3 * k, 3)
        noise = np.zeros((3 * k, 3 * k))
        nb = sigma_px**2 * juv[ok] @ juv[ok].transpose(0, 2, 1)
        nb += self.cfg.feature_terrain_sigma_m**2 * jh[ok][:, :, None] * jh[ok][:, None, :]
        for j in range(k):
            noise[3 * j:3 * j + 3, 3 * j:3 * j + 3] = nb[j]
        cross = jx @ s.cov
        big = np.zeros((n + 3 * k, n + 3 * k))
        big[:n, :n] = s.cov
        big[n:, :n] = cross
        big[:n, n:] = cross.T
        big[n:, n:] = cross @ jx.T + noise
        s.cov = 0.5 * (big + big.T)
        s.feat_ids = s.feat_ids + [i for i, good in zip(ids, ok, strict=True) if good]
        s.feat_x_pf = np.vstack([s.feat_x_pf, x_pf[ok]])

    def _rel_epipolar(self, m):
        s, c = self.state, self.cfg
        ids = np.asarray(m.track_id)
        uv = np.asarray(m.uv, float).reshape(-1, 2)
        if s.clone is None:
            self._clone(ids, uv)
            self._log(m, "relative", "epipolar", "initialised", n_obs=len(ids), n_used=0)
            return
        cl = s.clone
        if np.linalg.norm(cl["p"] - s.p) < max(c.epipolar_min_baseline_m, 1e-6):
            self._log(m, "relative", "epipolar", "no_prediction", n_obs=len(ids), n_used=0)
            return
        common, i2, i1 = np.intersect1d(ids, cl["ids"], return_indices=True)
        if len(common):
            # The scene is fixed to the rotating Moon: form the constraint in the planet-fixed
            # frame (in inertial axes the terrain moves |omega x r| ~ 4.6 m/s, a ~1 px bias
            # per track at 1 s between images); dtheta is a body-frame perturbation, so only the
            # position columns change (d p_pf = M d p_i).
            m1, m2 = inertial_from_pf(cl["t"]).T, inertial_from_pf(s.t).T
            if self.compiled:  # kernels.epipolar_batch: model, gating and update in one call
                cols = np.r_[0:6, self.nc:self.nc + 6].astype(np.int64)
                cam = self.camera
                status, nis, k, cov, dx = epipolar_batch(
                    s.cov, cols, _pf_quat(cl["t"], cl["q"]), m1 @ cl["p"], _pf_quat(s.t, s.q), m2 @ s.p,
                    np.ascontiguousarray(cl["uv"][i1]), np.ascontiguousarray(uv[i2]), self._bfc, cam.fx, cam.fy,
                    cam.cx, cam.cy, float(m.sigma_px), np.ascontiguousarray(m1), np.ascontiguousarray(m2),
                    self._gate_table(len(common)), self.nc if s.feat_ids and s.feat_consider else -1)
                if status < 0:
                    self._log(m, "relative", "epipolar", "gated", len(common), n_obs=len(common), n_used=0)
                else:
                    ok = status == 0
                    if ok:
                        s.cov = cov
                        s.inject(dx)
                    self._log(m, "relative", "epipolar", "accepted" if ok else "gated", k,
                              math.nan if status == 2 else nis, n_obs=len(common), n_used=k if ok else 0)
                self._clone(ids, uv)
                return
            y, j, var = epipolar_model(_pf_quat(cl["t"], cl["q"]), m1 @ cl["p"], _pf_quat(s.t, s.q), m2 @ s.p,
                                       cl["uv"][i1], uv[i2], self.camera, m.sigma_px)
            j[:, 3:6] = j[:, 3:6] @ m2
            j[:, 9:12] = j[:, 9:12] @ m1
            cols = np.r_[0:6, self.nc:self.nc + 6]  # H's non-zero columns: the pose now, the clone
            res = -y
            nis1 = res**2 / (np.sum((j @ s.cov[np.ix_(cols, cols)]) * j, axis=1) + var)
            use = nis1 <= self.gates(1)
            k = int(use.sum())
            if k:
                ok, nis = self._update(res[use], j[use], np.diag(var[use]), cols)
                self._log(m, "relative", "epipolar", "accepted" if ok else "gated", k, nis,
                          n_obs=len(common), n_used=k if ok else 0)
            else:
                self._log(m, "relative", "epipolar", "gated", len(common), n_obs=len(common), n_used=0)
        else:
            self._log(m, "relative", "epipolar", "no_prediction", n_obs=0, n_used=0)
        self._clone(ids, uv)

    def _clone(self, ids, uv):
        s = self.state
        nc = s.nc
        core = s.cov[:nc, :nc]
        big = np.zeros((nc + 6, nc + 6))
        big[:nc, :nc] = core
        big[nc:, :nc] = core[:6]
        big[:nc, nc:] = core[:, :6]
        big[nc:, nc:] = core[:6, :6]
        s.cov = big
        s.clone = dict(t=s.t, q=s.q.copy(), p=s.p.copy(), ids=np.asarray(ids).copy(), uv=np.asarray(uv, float).copy())

    # -- delays ----------------------------------------------------------------------------

    def process_delayed(self, m, seq: int) -> None:
        now = self.state.t
        kind, model = _kind_of(m, self.cfg)
        if now - m.t > self.cfg.max_delay_s + _T_EPS or not self.history:
            self._log(m, kind, model, "too_old")
            return
        snaps = self.history
        j = max((i for i, h in enumerate(snaps) if h.t <= m.t + _T_EPS), default=None)
        if j is None:
            self._log(m, kind, model, "too_old")
            return
        snap = snaps[j]
        del snaps[j + 1:]
        replay = sorted(
            [e for e in self.applied if e[0] >= snap.t - _T_EPS] + [(float(m.t), seq, m)],
            key=lambda e: (e[0], e[1] if e[2] is not m else math.inf),
        )
        self.applied = [e for e in self.applied if e[0] < snap.t - _T_EPS]
        self.state = snap.copy()
        self.replaying = True
        for t_e, seq_e, e in replay:
            self.advance(t_e)
            self.replaying = e is not m
            self.process(e, seq_e)
            self.replaying = True
        self.advance(now)
        self.replaying = False

    def prune(self) -> None:
        if self.history is None:
            return
        horizon = self.state.t - self.cfg.max_delay_s - self.cfg.propagation_dt_s
        while len(self.history) > 1 and self.history[1].t < horizon:
            self.history.pop(0)
        self.applied = [e for e in self.applied if e[0] >= self.history[0].t - _T_EPS]

    def result(self) -> FilterResult:
        o = self.out
        return FilterResult(o["t"], o["q"], o["p"], o["v"], o["bg"], o["ba"], o["cov"], self.updates, o["xi"],
                            o["cov_xi"], list(self.layout.labels), dict(self.layout.blocks))


#: former private name (kept: lunarsim.nav.navigate imports it)
_Filter = NavigationFilter


def _pf_quat(t: float, q_i_from_body: NDArray) -> NDArray[np.float64]:
    """``q_pf_from_body`` (4,) xyzw at time t: the z rotation of :func:`inertial_from_pf`
    (angle ``MOON_ROTATION_RATE t``) undone, as a quaternion product."""
    h = -0.5 * MOON_ROTATION_RATE * float(t)
    return quat_mul(np.array([0.0, 0.0, math.sin(h), math.cos(h)]), q_i_from_body)


def _kind_of(m, cfg: FilterConfig) -> tuple[str, str]:
    if isinstance(m, StarTrackerMeasurement):
        return "star_tracker", "attitude"
    if isinstance(m, AltimeterMeasurement):
        return "altimeter", "range"
    if isinstance(m, CraterLosMeasurement):
        return "crater", "tight" if cfg.crater_mode == "tight" else "off"
    if isinstance(m, PositionFixMeasurement):
        return "crater", "loose" if cfg.crater_mode == "loose" else "off"
    if isinstance(m, FeatureMeasurement):
        return "relative", cfg.relative_mode
    raise bad_value("measurements[i]", type(m).__name__, "a record of lunarsim.nav.measurements")


# ----------------------------------------------------------------------------- validation


def _finite(name: str, a, shape: tuple | None = None) -> NDArray[np.float64]:
    try:
        arr = np.asarray(a, dtype=float)
    except (TypeError, ValueError):
        raise bad_value(name, a, "a numeric array") from None
    if shape is not None and (arr.ndim != len(shape) or any(s not in (-1, d) for s, d in zip(shape, arr.shape, strict=True))):
        raise bad_value(f"{name}.shape", arr.shape, f"shape {shape} (-1: any)")
    bad = ~np.isfinite(arr)
    if bad.any():
        where = np.argwhere(bad)[0]
        idx = f"[{', '.join(map(str, where))}]" if arr.ndim else ""
        raise bad_value(f"{name}{idx}", float(arr[tuple(where)]), "a finite number")
    return arr


def _check_imu(imu: ImuBlock) -> None:
    if imu.output not in ("increments", "rates"):
        raise bad_value("imu.output", imu.output, "'increments' or 'rates'")
    t = _finite("imu.t", imu.t, (-1,))
    if len(t) < 2:
        raise bad_value("len(imu.t)", len(t), "at least 2 IMU samples")
    _finite("imu.gyro", imu.gyro, (len(t), 3))
    _finite("imu.accel", imu.accel, (len(t), 3))
    back = np.flatnonzero(np.diff(t) <= 0)
    if len(back):
        k = int(back[0]) + 1
        raise bad_value(f"imu.t[{k}]", float(t[k]), f"strictly increasing times (> imu.t[{k - 1}] = {t[k - 1]!r} s)")


def _check_init(init: InitialState, imu: ImuBlock, n_extra: int = 0) -> None:
    t0 = _finite("init.t", init.t, ())
    q = _finite("init.q_inertial_from_body", init.q_inertial_from_body, (4,))
    if not 0.5 < np.linalg.norm(q) < 2.0:
        raise bad_value("init.q_inertial_from_body", q, "a unit quaternion (x, y, z, w)")
    for name in ("position_i", "velocity_i", "gyro_bias", "accel_bias"):
        _finite(f"init.{name}", getattr(init, name), (3,))
    cov = _finite("init.cov", init.cov, (-1, -1))
    n = 15 + n_extra
    if cov.shape not in ((15, 15), (n, n)):
        raise bad_value("init.cov.shape", cov.shape, f"(15, 15) or, with the IMU error states, ({n}, {n})")
    if np.abs(cov - cov.T).max() > 1e-9 * max(1.0, np.abs(cov).max()) or np.linalg.eigvalsh(cov).min() < -1e-12 * np.abs(cov).max():
        raise bad_value("init.cov", f"{cov.shape} matrix", "a symmetric positive semi-definite covariance")
    if init.imu_errors is not None:
        _finite("init.imu_errors", init.imu_errors, (n_extra,))
    t = np.asarray(imu.t, float)
    ts = t[0] - (t[1] - t[0])
    if not ts - _T_EPS <= t0 < t[-1]:
        raise bad_value("init.t", float(t0), f"a time within the IMU span [{ts!r}, {t[-1]!r}) s")


def _check_measurements(measurements, t0: float, t1: float, camera) -> None:
    last: dict[str, float] = {}
    default = FilterConfig()  # (one, not one per record: a pydantic model costs ~50 us)
    for i, m in enumerate(measurements):
        name = f"measurements[{i}] ({type(m).__name__})"
        _kind_of(m, default)
        t = float(_finite(f"{name}.t", m.t, ()))
        if not t0 - _T_EPS <= t <= t1 + _T_EPS:
            raise bad_value(f"{name}.t", t, f"a time within the filter span [init.t = {t0!r}, last IMU sample {t1!r}] s")
        ta = available_at(m)
        if not (math.isfinite(ta) and ta >= t - _T_EPS):
            raise bad_value(f"{name}.t_available", ta, f"a finite time >= t = {t!r} s")
        key = type(m).__name__
        if t < last.get(key, -math.inf) - _T_EPS:
            raise bad_value(f"{name}.t", t, f"times not going backwards within the {key} stream (previous {last[key]!r} s)")
        last[key] = t
        if isinstance(m, StarTrackerMeasurement):
            _finite(f"{name}.q_inertial_from_body", m.q_inertial_from_body, (4,))
            _finite(f"{name}.cov_body", m.cov_body, (3, 3))
        elif isinstance(m, AltimeterMeasurement):
            if not (math.isnan(m.range_m) or math.isfinite(m.range_m)):  # NaN: no return, skipped
                raise bad_value(f"{name}.range_m", m.range_m, "a finite range [m] (or NaN: no return)")
            if not m.sigma_m > 0:
                raise bad_value(f"{name}.sigma_m", m.sigma_m, "a positive 1-sigma [m]")
            _finite(f"{name}.boresight_body", m.boresight_body, (3,))
        elif isinstance(m, PositionFixMeasurement):
            _finite(f"{name}.position_pf", m.position_pf, (3,))
            _finite(f"{name}.cov_pf", m.cov_pf, (3, 3))
        elif isinstance(m, CraterLosMeasurement | FeatureMeasurement):
            if camera is None:
                raise bad_value("camera", None, f"a CameraModel: {name} is an optical measurement")
            uv = _finite(f"{name}.uv", m.uv, (-1, 2))
            if isinstance(m, CraterLosMeasurement):
                _finite(f"{name}.landmark_pf", m.landmark_pf, (len(uv), 3))
                _finite(f"{name}.sigma_px", m.sigma_px, (len(uv),))
                _finite(f"{name}.landmark_sigma_m", m.landmark_sigma_m, (len(uv),))
            else:
                _finite(f"{name}.sigma_px", m.sigma_px, ())
                if len(np.asarray(m.track_id).reshape(-1)) != len(uv):
                    raise bad_value(f"{name}.track_id", np.shape(m.track_id), f"one id per uv row ({len(uv)})")


# ----------------------------------------------------------------------------- entry point


def run_filter(
    init: InitialState, imu: ImuBlock, measurements: Sequence, *, config: FilterConfig, imu_config,
    camera=None, raycast=None, phase_at: Callable[[float], str] | None = None, j2: bool = False,
    body: Body = MOON, record_times: NDArray | None = None, compiled: bool = True,
) -> FilterResult:
    """Run the error-state EKF over an IMU block and measurement records.

    Parameters
    ----------
    init : InitialState
        Estimate and covariance at ``init.t`` (within the IMU span).
    imu : ImuBlock
        Samples (increments or rates, body axes); the filter ends at the last sample.
    measurements : sequence of measurement records
        Any order across sensors (processed in the order of ``t_available``), but each
        record type's times must not go backwards.
    config : FilterConfig
    imu_config : lunarsim.datasets.config.ImuConfig
        Source of the process noise.
    camera : CameraModel, optional
        Needed for crater line-of-sight and feature records.
    raycast : callable, optional
        ``raycast(origins_pf, dirs_pf) -> range`` over the filter's terrain model (altimeter
        prediction, feature points); default the reference sphere of ``body``.
    phase_at : callable, optional
        ``t -> phase name`` for ``config.sensors_by_phase``.
    j2 : bool
        Gravity with J2 (use the trajectory's model).
    body : Body
    record_times : (M,) float, optional
        Output times (default: every ``propagation_dt_s`` from ``init.t``, and the last IMU time).
    compiled : bool
        Compiled kernels (default) or the numpy reference path (:attr:`NavigationFilter.compiled`;
        the same results to rounding).

    Returns
    -------
    FilterResult

    Raises
    ------
    InputError
        Non-finite or non-increasing IMU samples, measurements outside ``[init.t, last IMU
        time]`` or going backwards, an optical record without ``camera``, malformed arrays.
    """
    if not isinstance(config, FilterConfig):
        raise bad_value("config", type(config).__name__, "a FilterConfig")
    _check_imu(imu)
    _check_init(init, imu, ImuErrorLayout(config.imu_error_states).n)
    t_last = float(np.asarray(imu.t)[-1])
    _check_measurements(measurements, float(init.t), t_last, camera)
    f = NavigationFilter(init, imu, config, imu_config, camera, raycast, phase_at, j2, body, record_times)
    f.compiled = bool(compiled)
    order = sorted(range(len(measurements)), key=lambda i: (available_at(measurements[i]), i))
    if any(available_at(m) > m.t + _T_EPS for m in measurements):
        f.enable_history()
    for i in order:
        m = measurements[i]
        f.advance(available_at(m))
        if m.t < f.state.t - _T_EPS:
            f.process_delayed(m, i)
        else:
            f.advance(m.t)
            f.process(m, i)
        f.prune()
    f.advance(t_last)
    return f.result()
