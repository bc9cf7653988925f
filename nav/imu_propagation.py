"""Strapdown mechanisation and error-state propagation of the navigation filter.

Nominal state: ``q_inertial_from_body`` (4,) xyzw, position ``p_i`` and velocity ``v_i``
(Moon-centred inertial, :mod:`lunarsim.datasets.orbits`), gyro bias ``b_g`` [rad/s] and
accelerometer bias ``b_a`` [m/s^2] (body axes). Error state (15,):
``[dtheta, dp, dv, dbg, dba]`` with the right (body-frame) attitude perturbation
``q_true = q_est * exp(dtheta)`` and ``dx = x_true - x_est`` for the others.

Mechanisation (per IMU sample, same conventions as :mod:`lunarsim.datasets.navsensors`): the
increment k covers ``(t_k - dt_k, t_k]``; attitude ``q_k = q_{k-1} * exp(dtheta_k - b_g dt_k)``
(exact per increment), velocity ``v_k = v_{k-1} + R(q_{k-1}) (dv_k - b_a dt_k)`` plus
gravity, position trapezoidal. Gravity is the trajectories' model
(:func:`lunarsim.datasets.orbits.gravity`, point mass + optional J2), evaluated at the start
and the predicted end of a group and taken linear in time in between (integrated exactly).
Everything is vectorised over the group except the attitude product (plain floats).

Covariance: one discrete step per group, ``Phi = I + F T + (F T)^2 / 2 + (F T)^3 / 6`` with F at the
group's mean rate, specific force and attitude, ``Qd = Qc T + (F Qc + Qc F') T^2/2 +
F Qc F' T^3/3``. Optional IMU error states (:class:`ImuErrorLayout`: scale factors,
misalignments, Gauss-Markov bias parts) extend F after the 15 core columns.
"""

from __future__ import annotations

import math

import numpy as np
from numpy.typing import NDArray

from lunarsim.frames import MOON, Body

__all__ = [
    "skew",
    "quat_mul",
    "quat_from_rotvec",
    "rotvec_from_quat",
    "matrix_from_quat",
    "integrate_group",
    "discrete_transition",
    "gravity_gradient",
    "IMU_ERROR_STATES",
    "ImuErrorLayout",
]

#: correlation time of the scale-factor inflation of the bias densities [s]
_SF_CORRELATION_S = 60.0
_I3, _MINUS_I3, _I15 = np.eye(3), -np.eye(3), np.eye(15)
_F_TEMPLATE = np.zeros((15, 15))
_F_TEMPLATE[0:3, 9:12] = _MINUS_I3
_F_TEMPLATE[3:6, 6:9] = _I3
#: optional IMU error-state groups, in state order (``FilterConfig.imu_error_states``)
IMU_ERROR_STATES = ("scale_factor", "misalignment", "bias_gauss_markov")
#: off-diagonal entries (row, column) of a misalignment matrix, in state order
MISALIGNMENT_ENTRIES = ((0, 1), (0, 2), (1, 0), (1, 2), (2, 0), (2, 1))
_OFF_ROWS = np.array([r for r, _ in MISALIGNMENT_ENTRIES])
_OFF_COLS = np.array([c for _, c in MISALIGNMENT_ENTRIES])


class ImuErrorLayout:
    """The optional IMU error states after the 15 core ones (state order).

    The sensor model (:mod:`lunarsim.datasets.navsensors`, :mod:`lunarsim.nav.behaviour`) is
    ``measured = (I + E) truth + bias + noise`` with ``E = diag(scale) + misalignment``
    (off-diagonal, :data:`MISALIGNMENT_ENTRIES`), constant over a run. With
    ``scale_factor`` the filter estimates the 3 gyro then the 3 accelerometer scale factors
    (relative, unitless); with ``misalignment`` the 6 gyro then the 6 accelerometer
    off-diagonal entries [rad]; both: scale factors first. The increments are corrected as
    ``(I + E_est)^-1 (measured - bias dt)`` and the error ``dE = E_true - E_est`` enters the
    rates as ``-dE omega`` (``-U(omega) de``, :meth:`input_jacobians`). With
    ``bias_gauss_markov`` the bias is split as the truth has it: the core bias states become
    random constants (the turn-on bias) and 3 gyro + 3 accelerometer first-order Gauss-Markov
    states (last; sigma = bias instability, correlation time from ImuConfig) add to them;
    the bias of the increments is their sum.
    """

    def __init__(self, states=()):
        bad = [s for s in states if s not in IMU_ERROR_STATES]
        if bad:
            raise ValueError(f"imu_error_states = {list(states)!r}: expected names among {IMU_ERROR_STATES}")
        self.states = tuple(s for s in IMU_ERROR_STATES if s in states)
        self.blocks: dict[str, slice] = {}  # block name -> columns within the extra states
        self.labels: list[str] = []
        k = 0
        for s, n in (("scale_factor", 3), ("misalignment", 6), ("bias_gauss_markov", 3)):
            if s in self.states:
                for sensor in ("gyro", "accel"):
                    self.blocks[f"{sensor}_{s}"] = slice(k, k + n)
                    axes = [f"{'xyz'[r]}{'xyz'[c]}" for r, c in MISALIGNMENT_ENTRIES] if n == 6 else "xyz"
                    self.labels += [f"{sensor}_{s}_{a}" for a in axes]
                    k += n
        self.n = k
        # input_jacobians as one scatter per sensor: u[rows, cols] = [w, 1][src]
        self._scatter = {}
        for sensor in ("gyro", "accel"):
            rows, cols, src = [], [], []
            sl = self.blocks.get(f"{sensor}_scale_factor")
            if sl is not None:
                rows += [0, 1, 2]
                cols += [sl.start, sl.start + 1, sl.start + 2]
                src += [0, 1, 2]
            sl = self.blocks.get(f"{sensor}_misalignment")
            if sl is not None:
                rows += _OFF_ROWS.tolist()
                cols += (sl.start + np.arange(6)).tolist()
                src += _OFF_COLS.tolist()
            sl = self.blocks.get(f"{sensor}_bias_gauss_markov")
            if sl is not None:  # enters as the bias does
                rows += [0, 1, 2]
                cols += [sl.start, sl.start + 1, sl.start + 2]
                src += [3, 3, 3]
            self._scatter[sensor] = (np.array(rows, int), np.array(cols, int), np.array(src, int))

    def matrices(self, x: NDArray) -> tuple[NDArray, NDArray]:
        """Error matrices (E_gyro, E_accel) (3, 3) of the extra-state values ``x`` (n,)."""
        eg, ea = np.zeros((3, 3)), np.zeros((3, 3))
        for e, sensor in ((eg, "gyro"), (ea, "accel")):
            sl = self.blocks.get(f"{sensor}_scale_factor")
            if sl is not None:
                e[[0, 1, 2], [0, 1, 2]] = x[sl]
            sl = self.blocks.get(f"{sensor}_misalignment")
            if sl is not None:
                e[_OFF_ROWS, _OFF_COLS] = x[sl]
        return eg, ea

    def input_jacobians(self, omega_b: NDArray, f_b: NDArray) -> tuple[NDArray, NDArray]:
        """(U_g, U_a) (3, n): ``dE omega = U_g de`` and ``dE f = U_a de`` (zero outside each
        sensor's columns)."""
        ug, ua = np.zeros((3, self.n)), np.zeros((3, self.n))
        for u, sensor, w in ((ug, "gyro", omega_b), (ua, "accel", f_b)):
            rows, cols, src = self._scatter[sensor]
            u[rows, cols] = np.append(w, 1.0)[src]
        return ug, ua

    def gauss_markov(self, imu_config) -> tuple[NDArray, NDArray]:
        """(decay, density) (n,): the extra states' F diagonal ``-1 / tau`` and white-noise
        density ``2 sigma^2 / tau`` (zero but for the Gauss-Markov bias states)."""
        c = imu_config
        decay, q = np.zeros(self.n), np.zeros(self.n)
        for sensor, sig, tau in (("gyro", c.gyro_bias_instability, c.gyro_bias_correlation_s),
                                 ("accel", c.accel_bias_instability, c.accel_bias_correlation_s)):
            sl = self.blocks.get(f"{sensor}_bias_gauss_markov")
            if sl is not None:
                decay[sl], q[sl] = -1.0 / tau, 2.0 * sig**2 / tau
        return decay, q

    def bias_parts(self, x: NDArray) -> tuple[NDArray, NDArray]:
        """The Gauss-Markov bias estimates (gyro, accel) (3,) in ``x`` (zeros without them)."""
        sg, sa = self.blocks.get("gyro_bias_gauss_markov"), self.blocks.get("accel_bias_gauss_markov")
        return (x[sg] if sg is not None else np.zeros(3)), (x[sa] if sa is not None else np.zeros(3))

    def prior_sigma(self, imu_config) -> NDArray[np.float64]:
        """1-sigma (n,) of the extra states from the IMU spec (ppm, urad)."""
        c = imu_config
        spec = {"gyro_scale_factor": c.gyro_scale_factor_ppm * 1e-6, "accel_scale_factor": c.accel_scale_factor_ppm * 1e-6,
                "gyro_misalignment": c.gyro_misalignment_urad * 1e-6, "accel_misalignment": c.accel_misalignment_urad * 1e-6,
                "gyro_bias_gauss_markov": c.gyro_bias_instability, "accel_bias_gauss_markov": c.accel_bias_instability}
        out = np.zeros(self.n)
        for name, sl in self.blocks.items():
            out[sl] = spec[name]
        return out

    def truth(self, gyro_matrix: NDArray, accel_matrix: NDArray) -> NDArray[np.float64]:
        """Extra-state values (n,) of true sensor matrices ``I + E`` (3, 3)."""
        out = np.zeros(self.n)
        for sensor, m in (("gyro", gyro_matrix), ("accel", accel_matrix)):
            e = np.asarray(m, float) - np.eye(3)
            sl = self.blocks.get(f"{sensor}_scale_factor")
            if sl is not None:
                out[sl] = np.diag(e)
            sl = self.blocks.get(f"{sensor}_misalignment")
            if sl is not None:
                out[sl] = e[_OFF_ROWS, _OFF_COLS]
        return out


def skew(v: NDArray) -> NDArray[np.float64]:
    """Cross-product matrix [v x] (3, 3) of a (3,) vector."""
    x, y, z = v
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


def quat_mul(a: NDArray, b: NDArray) -> NDArray[np.float64]:
    """Hamilton product a * b of xyzw quaternions ((4,) or (N, 4), broadcast)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    if a.ndim == 1 and b.ndim == 1:
        ax, ay, az, aw = a.tolist()
        bx, by, bz, bw = b.tolist()
        return np.array([
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
            aw * bw - ax * bx - ay * by - az * bz,
        ])
    ax, ay, az, aw = a[..., 0], a[..., 1], a[..., 2], a[..., 3]
    bx, by, bz, bw = b[..., 0], b[..., 1], b[..., 2], b[..., 3]
    return np.stack([
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
        aw * bw - ax * bx - ay * by - az * bz,
    ], axis=-1)


def quat_from_rotvec(v: NDArray) -> NDArray[np.float64]:
    """xyzw quaternions of rotation vectors ((3,) or (N, 3)) [rad]."""
    v = np.asarray(v, float)
    if v.ndim == 1:
        x, y, z = v.tolist()
        ang = math.sqrt(x * x + y * y + z * z)
        k = 0.5 - ang * ang / 48.0 if ang < 1e-6 else math.sin(0.5 * ang) / ang
        return np.array([k * x, k * y, k * z, math.cos(0.5 * ang)])
    ang = np.sqrt(np.einsum("ij,ij->i", v, v))[:, None]
    small = ang < 1e-6
    # sin(a/2)/a, series for small angles
    k = np.where(small, 0.5 - ang * ang / 48.0, np.sin(0.5 * ang) / np.where(small, 1.0, ang))
    return np.concatenate([v * k, np.cos(0.5 * ang)], axis=1)


def quat_retract(q: NDArray, dtheta: NDArray) -> NDArray[np.float64]:
    """Unit ``q * exp(dtheta)`` (4,) of a quaternion (4,) and a body rotation vector (3,),
    in plain floats (the filter's error injection)."""
    x1, y1, z1, w1 = quat_from_rotvec(dtheta).tolist()
    x0, y0, z0, w0 = q.tolist()
    x, y, z, w = (
        w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
        w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
        w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
        w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
    )
    n = 1.0 / math.sqrt(x * x + y * y + z * z + w * w)
    return np.array([x * n, y * n, z * n, w * n])


def rotvec_from_quat(q: NDArray) -> NDArray[np.float64]:
    """Rotation vector (3,) [rad] of an xyzw quaternion (4,), angle in [0, pi]."""
    q = np.asarray(q, float)
    if q[3] < 0.0:
        q = -q
    s = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2])
    if s < 1e-9:
        return 2.0 * q[:3] / q[3]
    return q[:3] * (2.0 * math.atan2(s, q[3]) / s)


def matrix_from_quat(q: NDArray) -> NDArray[np.float64]:
    """Rotation matrices ((3, 3) or (N, 3, 3)) of unit xyzw quaternions ((4,) or (N, 4))."""
    q = np.asarray(q, float)
    if q.ndim == 1:
        x, y, z, w = q.tolist()
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
    x, y, z, w = q[..., 0], q[..., 1], q[..., 2], q[..., 3]
    m = np.empty(q.shape[:-1] + (3, 3))
    m[..., 0, 0] = 1 - 2 * (y * y + z * z)
    m[..., 0, 1] = 2 * (x * y - w * z)
    m[..., 0, 2] = 2 * (x * z + w * y)
    m[..., 1, 0] = 2 * (x * y + w * z)
    m[..., 1, 1] = 1 - 2 * (x * x + z * z)
    m[..., 1, 2] = 2 * (y * z - w * x)
    m[..., 2, 0] = 2 * (x * z - w * y)
    m[..., 2, 1] = 2 * (y * z + w * x)
    m[..., 2, 2] = 1 - 2 * (x * x + y * y)
    return m


def _gravity1(p: NDArray, body: Body, j2: bool) -> NDArray[np.float64]:
    """:func:`lunarsim.datasets.orbits.gravity` at one point, in plain floats (same formula)."""
    x, y, z = p.tolist()
    r2 = x * x + y * y + z * z
    rn = math.sqrt(r2)
    k0 = -body.gm_m3_s2 / (r2 * rn)
    gx, gy, gz = k0 * x, k0 * y, k0 * z
    if j2:
        z2 = z * z / r2
        k = 1.5 * body.j2 * body.gm_m3_s2 * body.radius_m**2 / (r2 * r2 * rn)
        c = k * (5.0 * z2 - 1.0)
        gx, gy, gz = gx + c * x, gy + c * y, gz + c * z - 2.0 * k * z
    return np.array([gx, gy, gz])


def gravity_gradient(p_i: NDArray, body: Body = MOON) -> NDArray[np.float64]:
    """d(gravity)/d(position) (3, 3) [1/s^2] of the point mass (J2 neglected: ~1e-3 of it)."""
    r2 = float(p_i @ p_i)
    k = body.gm_m3_s2 / (r2 * math.sqrt(r2))
    return (3.0 * k / r2) * np.outer(p_i, p_i) - k * _I3


def integrate_group(
    q: NDArray, p: NDArray, v: NDArray, dtheta: NDArray, dv: NDArray, dt: NDArray, *,
    body: Body = MOON, j2: bool = False,
) -> tuple[NDArray, NDArray, NDArray]:
    """Integrate bias-corrected IMU increments (the nominal state, see module docstring).

    Gravity is taken linear in time between its values at the start and at the (predicted)
    end of the group and integrated exactly; the prediction uses the start value (its error,
    ~1e-3 m over a 0.1 s group, changes the end gravity by < 1e-8 m/s^2).

    Parameters
    ----------
    q : (4,) float64
        ``q_inertial_from_body`` at the start, xyzw.
    p, v : (3,) float64
        Inertial position [m] and velocity [m/s] at the start.
    dtheta, dv : (K, 3) float64
        Bias-corrected delta-angles [rad] and delta-velocities [m/s], body axes (of the
        sample's start).
    dt : (K,) float64
        Sample durations [s].

    Returns
    -------
    q, p, v : the state at the end of the last sample.
    """
    x0, y0, z0, w0 = q.tolist()
    vx, vy, vz = v.tolist()
    dts = dt.tolist()
    n = len(dts)
    sx = sy = sz = 0.0  # cumulative inertial delta-v (no gravity)
    px = py = pz = 0.0  # sum of trapezoid weight x cumulative delta-v
    wt = wt2 = tau = 0.0  # sums of weight x tau, weight x tau^2
    for k, ((ax, ay, az), (ux, uy, uz)) in enumerate(zip(dtheta.tolist(), dv.tolist(), strict=True)):
        # rotate the delta-v by the attitude at the sample start: u + w t + q x t, t = 2 q x u
        tx, ty, tz = 2.0 * (y0 * uz - z0 * uy), 2.0 * (z0 * ux - x0 * uz), 2.0 * (x0 * uy - y0 * ux)
        sx += ux + w0 * tx + y0 * tz - z0 * ty
        sy += uy + w0 * ty + z0 * tx - x0 * tz
        sz += uz + w0 * tz + x0 * ty - y0 * tx
        d = dts[k]
        tau += d
        w = 0.5 * (d + dts[k + 1]) if k + 1 < n else 0.5 * d
        px, py, pz = px + w * sx, py + w * sy, pz + w * sz
        wt += w * tau
        wt2 += w * tau * tau
        # attitude: q * exp(dtheta), series in a^2 (|dtheta| < 0.01 rad), else exact
        a2 = ax * ax + ay * ay + az * az
        if a2 < 1e-4:
            sh = 0.5 - a2 / 48.0 + a2 * a2 / 3840.0
            ch = 1.0 - a2 / 8.0 + a2 * a2 / 384.0
        else:
            ang = math.sqrt(a2)
            sh, ch = math.sin(0.5 * ang) / ang, math.cos(0.5 * ang)
        x1, y1, z1, w1 = sh * ax, sh * ay, sh * az, ch
        x0, y0, z0, w0 = (
            w0 * x1 + x0 * w1 + y0 * z1 - z0 * y1,
            w0 * y1 - x0 * z1 + y0 * w1 + z0 * x1,
            w0 * z1 + x0 * y1 - y0 * x1 + z0 * w1,
            w0 * w1 - x0 * x1 - y0 * y1 - z0 * z1,
        )
    nq = 1.0 / math.sqrt(x0 * x0 + y0 * y0 + z0 * z0 + w0 * w0)
    q_end = np.array([x0 * nq, y0 * nq, z0 * nq, w0 * nq])
    wsum = tau - 0.5 * dts[0]  # sum of the trapezoid weights on v_1..v_K
    base = p + v * (0.5 * dts[0] + wsum) + np.array([px, py, pz])
    g0 = _gravity1(p, body, j2)
    g1 = _gravity1(base + g0 * wt, body, j2)
    # v_k = v_0 + S_k + g0 tau + (g1 - g0) tau^2 / (2 T)
    dg = (g1 - g0) / (2.0 * tau)
    p_end = base + g0 * wt + dg * wt2
    v_end = v + np.array([sx, sy, sz]) + g0 * tau + dg * (tau * tau)
    return q_end, p_end, v_end


def noise_densities(imu_config) -> NDArray[np.float64]:
    """Continuous white-noise densities (15,) in error-state order:
    [gyro ARW^2 (rad^2/s), 0 (position), accel VRW^2 (m^2/s^3), gyro-bias and accel-bias
    random-walk densities 2 sigma^2 / tau (rad^2/s^3, m^2/s^5)], 3 per block."""
    c = imu_config
    qg, qa = c.gyro_arw**2, c.accel_vrw**2
    qbg = 2.0 * c.gyro_bias_instability**2 / c.gyro_bias_correlation_s
    qba = 2.0 * c.accel_bias_instability**2 / c.accel_bias_correlation_s
    return np.repeat([qg, 0.0, qa, qbg, qba], 3)


def discrete_transition(
    r_ib: NDArray, omega_b: NDArray, f_b: NDArray, p_i: NDArray, big_t: float,
    densities: NDArray, *, tau_g: float | None, tau_a: float | None,
    sf_g: float = 0.0, sf_a: float = 0.0, body: Body = MOON, u_g: NDArray | None = None,
    u_a: NDArray | None = None, decay: NDArray | None = None, q_extra: NDArray | None = None,
) -> tuple[NDArray, NDArray]:
    """Discrete (Phi, Qd) (15 + n, 15 + n) of the core error state over a group of duration T.

    F is continuous-time: the mechanisation rotates each delta-v with the attitude at the
    start of its sample, so its bias-to-velocity coupling is smaller than F's by ~dt / T
    (5 % for 20 samples a group; tested against finite differences).

    Parameters
    ----------
    r_ib : (3, 3) inertial_from_body at mid-group.
    omega_b, f_b : (3,) mean body rate [rad/s] and specific force [m/s^2].
    p_i : (3,) position [m] (gravity gradient).
    big_t : float, group duration [s].
    densities : (15,) from :func:`noise_densities`.
    tau_g, tau_a : Gauss-Markov correlation times [s], or None for random walks.
    sf_g, sf_a : relative scale-factor + misalignment 1-sigma (inflation of the bias
        densities by ``(sf |omega|)^2`` and ``(sf |f|)^2`` over a 60 s correlation).
    u_g, u_a : (3, n) input Jacobians of the n optional IMU error states
        (:meth:`ImuErrorLayout.input_jacobians`).
    decay, q_extra : (n,) their F diagonal and noise densities (:meth:`ImuErrorLayout.gauss_markov`;
        default 0: random constants).
    """
    n_x = 0 if u_g is None else u_g.shape[1]
    if n_x:
        f = np.zeros((15 + n_x, 15 + n_x))
        f[:15, :15] = _F_TEMPLATE
        f[0:3, 15:] = -u_g
        f[6:9, 15:] = -r_ib @ u_a
        if decay is not None:
            f[15:, 15:] = np.diag(decay)
        eye = np.eye(15 + n_x)
    else:
        f = _F_TEMPLATE.copy()
        eye = _I15
    f[0:3, 0:3] = -skew(omega_b)
    f[6:9, 0:3] = -r_ib @ skew(f_b)
    f[6:9, 3:6] = gravity_gradient(p_i, body)
    f[6:9, 12:15] = -r_ib
    if tau_g is not None:
        f[9:12, 9:12] = _MINUS_I3 / tau_g
    if tau_a is not None:
        f[12:15, 12:15] = _MINUS_I3 / tau_a
    ft = f * big_t
    ft2 = ft @ ft
    phi = eye + ft + 0.5 * ft2 + (ft2 @ ft) * (1.0 / 6.0)
    qc = densities if not n_x else np.r_[densities, np.zeros(n_x) if q_extra is None else q_extra]
    if sf_g or sf_a:
        qc = qc.copy()
        qc[9:12] += 2.0 * (sf_g * float(np.linalg.norm(omega_b))) ** 2 / _SF_CORRELATION_S
        qc[12:15] += 2.0 * (sf_a * float(np.linalg.norm(f_b))) ** 2 / _SF_CORRELATION_S
    # velocity noise enters through R: R diag(q) R' = q I for an isotropic density
    fq = f * qc[None, :]  # F Qc with Qc diagonal
    qd = np.diag(qc * big_t) + (fq + fq.T) * (0.5 * big_t**2) + (fq @ f.T) * (big_t**3 / 3.0)
    return phi, 0.5 * (qd + qd.T)
