"""Powered-descent guidance: Apollo-style quartic targeting with a thrust/mass model.

Guidance law
------------
Each phase targets a position ``r_T``, velocity ``v_T`` and kinematic acceleration ``a_T``
(planet-fixed, relative to the rotating Moon) at a fixed end time. With ``T = t_go`` the
acceleration that follows the quartic-in-time path through the current (r, v) and the target
(r_T, v_T, a_T) is (Klumpp's "quadratic acceleration" form of Apollo P63/P64)::

    a_cmd = a_T + 12 (r_T - r) / T^2 - 6 (v + v_T) / T

applied in closed loop (recomputed from the current state). Along the path the command is
self-consistent (no disturbance: the path *is* the quartic). When ``t_go`` falls below
``freeze_s`` the polynomial is frozen and flown open loop, so the gains never blow up.

Phases (times after powered-descent initiation, PDI, at the descent-orbit periapsis):

1. braking: PDI -> high gate (``high_gate_altitude_m`` above the site, uprange, moving
   towards the site at ``high_gate_speed_m_s``); the target acceleration equals the
   approach phase's initial command so the thrust vector is continuous: the pitch-over to
   upright happens around the high gate (~2 km);
2. approach: high gate -> low gate (``low_gate_altitude_m`` straight above the site,
   descending at ``terminal_speed_m_s``, zero acceleration);
3. terminal: vertical descent at constant ``terminal_speed_m_s`` to touchdown at the site.

Thrust: the specific force ``f = a_cmd - g(r) + 2 w x v + w x (w x r)`` (pf dynamics with the
Moon's rotation w), clipped to ``max_thrust / m``; mass ``dm/dt = -m |f| / (Isp g0)``
(rocket equation). Everything is integrated together with DOP853, so position, velocity,
specific force and mass are mutually consistent.

Phase geometry (1-D, along the downrange direction): the approach decelerates linearly to
zero (range ``V_hg T_a / 3``, initial deceleration ``2 V_hg / T_a``); the high-gate sink rate
``2 (h_lg - h_hg) / T_a + v_term`` makes the initial vertical command zero. The braking
duration, unless given, is ``(V_pdi - V_hg) / ((5 a_0 + |a_hg|) / 6)`` with
``a_0 = braking_throttle * max_thrust / mass`` (a flat-topped deceleration profile), and the
braking range is that of the quadratic acceleration profile from ``-a_0`` to the gate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.integrate import solve_ivp

from lunarsim.errors import ConfigError
from lunarsim.frames import MOON, Body, SiteFrame

from .config import GuidanceConfig, VehicleConfig
from .orbits import ATOL, OMEGA_VEC, RTOL, Segment, gravity, pf_to_inertial, rot_z

#: Standard gravity for the rocket equation [m/s^2].
G0 = 9.80665


# ----------------------------------------------------------------------------- the law


def quartic_command(r, v, t_go, r_t, v_t, a_t) -> NDArray[np.float64]:
    """Closed-loop quartic targeting command (N, 3) [m/s^2]; r, v (N, 3); t_go (N,) [s]."""
    tg = np.asarray(t_go, dtype=np.float64).reshape(-1, 1)
    return a_t + 12.0 * (r_t - r) / tg**2 - 6.0 * (np.asarray(v) + v_t) / tg


def quartic_coefficients(r, v, t_go: float, r_t, v_t, a_t) -> tuple[NDArray, NDArray]:
    """Jerk and snap at the target (j, q) of the quartic through (r, v) and (r_T, v_T, a_T).

    The path is ``a(s) = a_T - j s + q s^2 / 2`` with ``s`` the time to go.
    """
    tt = float(t_go)
    d_r = np.asarray(r) - r_t + v_t * tt - 0.5 * a_t * tt**2
    d_v = np.asarray(v) - v_t + a_t * tt
    j = -(24.0 * d_r + 6.0 * d_v * tt) / tt**3
    q = 3.0 * j / tt - 6.0 * d_v / tt**3
    return j, q


def _solve_profile(v0: float, a0: float, vt: float, at: float, t: float) -> tuple[float, float]:
    """1-D quadratic acceleration a(tau) = a0 + j tau + q tau^2 / 2 with a(T) = at and
    integral vt - v0. Returns (j, q)."""
    m = np.array([[t, t**2 / 2], [t**2 / 2, t**3 / 6]])
    j, q = np.linalg.solve(m, np.array([at - a0, vt - v0 - a0 * t]))
    return float(j), float(q)


def _omega_cross(x: NDArray) -> NDArray:
    """OMEGA_VEC x x for (..., 3) x: the floating-point operations of np.cross (the same bits),
    without its overhead (the descent's right-hand side calls it ~5000 times)."""
    w0, w1, w2 = OMEGA_VEC
    x0, x1, x2 = x[..., 0], x[..., 1], x[..., 2]
    return np.stack([w1 * x2 - w2 * x1, w2 * x0 - w0 * x2, w0 * x1 - w1 * x0], axis=-1)


# ----------------------------------------------------------------------------- design


@dataclass(frozen=True)
class DescentDesign:
    """Phase timing and downrange geometry of a powered descent (before the PDI state is known).

    Attributes
    ----------
    braking_s, approach_s, terminal_s : float
        Phase durations [s].
    braking_range_m : float
        Downrange distance PDI -> high gate [m].
    high_gate_range_m : float
        Distance of the high gate uprange of the site [m].
    high_gate_sink_m_s : float
        Vertical velocity at the high gate (negative: descending) [m/s].
    high_gate_accel_m_s2 : float
        Downrange kinematic acceleration targeted at the high gate [m/s^2].
    """

    braking_s: float
    approach_s: float
    terminal_s: float
    braking_range_m: float
    high_gate_range_m: float
    high_gate_sink_m_s: float
    high_gate_accel_m_s2: float

    @property
    def duration_s(self) -> float:
        return self.braking_s + self.approach_s + self.terminal_s

    @property
    def ground_range_m(self) -> float:
        """PDI to site ground distance [m]."""
        return self.braking_range_m + self.high_gate_range_m


def design_descent(
    guidance: GuidanceConfig, vehicle: VehicleConfig, pdi_speed_m_s: float
) -> DescentDesign:
    """Durations and ranges of the three phases for a PDI at ``pdi_speed_m_s`` (horizontal)."""
    g = guidance
    t_a = g.approach_duration_s
    v_hg = g.high_gate_speed_m_s
    x_hg = v_hg * t_a / 3.0
    a_hg = -2.0 * v_hg / t_a
    sink = 2.0 * (g.low_gate_altitude_m - g.high_gate_altitude_m) / t_a + g.terminal_speed_m_s
    if pdi_speed_m_s <= v_hg:
        raise ConfigError(
            f"guidance.high_gate_speed_m_s = {v_hg!r}: expected below the PDI speed "
            f"{pdi_speed_m_s:.1f} m/s"
        )
    a0 = g.braking_throttle * vehicle.max_thrust_n / vehicle.mass_kg
    t_b = g.braking_duration_s
    if t_b is None:
        t_b = (pdi_speed_m_s - v_hg) / ((5.0 * a0 + abs(a_hg)) / 6.0)
    j, q = _solve_profile(pdi_speed_m_s, -a0, v_hg, a_hg, t_b)
    x_b = pdi_speed_m_s * t_b - a0 * t_b**2 / 2 + j * t_b**3 / 6 + q * t_b**4 / 24
    return DescentDesign(
        braking_s=float(t_b), approach_s=t_a, terminal_s=g.terminal_duration_s,
        braking_range_m=float(x_b), high_gate_range_m=x_hg,
        high_gate_sink_m_s=sink, high_gate_accel_m_s2=a_hg,
    )


@dataclass(frozen=True)
class Phase:
    """One guidance phase: targets (planet-fixed) reached at ``t_end`` [s]."""

    name: str
    t_start: float
    t_end: float
    r_t: NDArray[np.float64]
    v_t: NDArray[np.float64]
    a_t: NDArray[np.float64]


def build_phases(
    design: DescentDesign, guidance: GuidanceConfig, site: SiteFrame, downrange_site: ArrayLike,
    t0: float,
) -> list[Phase]:
    """Phase targets in pf from the design, the site frame and the downrange direction (ENU)."""
    d = np.asarray(downrange_site, dtype=np.float64)
    d = np.array([d[0], d[1], 0.0]) / math.hypot(d[0], d[1])
    up = np.array([0.0, 0.0, 1.0])
    g = guidance
    vt = -g.terminal_speed_m_s
    hg_r = site.to_pf(-design.high_gate_range_m * d + g.high_gate_altitude_m * up)
    hg_v = site.vector_to_pf(g.high_gate_speed_m_s * d + design.high_gate_sink_m_s * up)
    hg_a = site.vector_to_pf(design.high_gate_accel_m_s2 * d)
    lg_r = site.to_pf(g.low_gate_altitude_m * up)
    vz = site.vector_to_pf(vt * up)
    zero = np.zeros(3)
    t1 = t0 + design.braking_s
    t2 = t1 + design.approach_s
    t3 = t2 + design.terminal_s
    return [
        Phase("braking", t0, t1, hg_r, hg_v, hg_a),
        Phase("approach", t1, t2, lg_r, vz, zero),
        Phase("terminal", t2, t3, site.origin_pf.copy(), vz, zero),
    ]


# ----------------------------------------------------------------------------- the segment


@dataclass
class _Piece:
    t0: float
    t1: float
    sol: object
    phase: Phase
    frozen: tuple[NDArray, NDArray] | None  # (j, q) when open loop


class PoweredDescentSegment(Segment):
    """Closed-loop powered descent integrated in pf, evaluated in the inertial frame.

    Parameters
    ----------
    phases : list of Phase
        From :func:`build_phases`; the segment runs from ``phases[0].t_start`` to the end of the
        last phase, then rests on the ground for ``hold_s``.
    r0_i, v0_i : (3,) float64
        Inertial state at PDI.
    vehicle : VehicleConfig
    normal_i : (3,) float64
        Cross-track unit vector (the orbit normal at PDI), inertial.
    freeze_s : float
        Open-loop interval at the end of each phase (capped at 5 % of the phase).
    """

    def __init__(
        self, phases: list[Phase], r0_i: ArrayLike, v0_i: ArrayLike, vehicle: VehicleConfig,
        *, normal_i: ArrayLike, body: Body = MOON, j2: bool = False, hold_s: float = 0.0,
        freeze_s: float = 5.0,
    ):
        t0 = phases[0].t_start
        self.t_touchdown = phases[-1].t_end
        super().__init__(t0=t0, t1=self.t_touchdown + hold_s, body=body, j2=j2)
        self.phases = phases
        self.vehicle = vehicle
        self._normal = np.asarray(normal_i, dtype=np.float64).reshape(3)
        r_pf, v_pf = (x[0] for x in _to_pf(t0, r0_i, v0_i))
        y = np.r_[r_pf, v_pf, vehicle.mass_kg]
        self.pieces: list[_Piece] = []
        for ph in phases:
            tf = ph.t_end - min(freeze_s, 0.05 * (ph.t_end - ph.t_start))
            piece = self._integrate(ph, ph.t_start, tf, y, None)
            y = piece.sol(tf)
            jq = quartic_coefficients(y[:3], y[3:6], ph.t_end - tf, ph.r_t, ph.v_t, ph.a_t)
            piece2 = self._integrate(ph, tf, ph.t_end, y, jq)
            y = piece2.sol(ph.t_end)
            self.pieces += [piece, piece2]
        self.touchdown_pf = y[:3].copy()
        self.touchdown_velocity_pf = y[3:6].copy()
        self.final_mass_kg = float(y[6])
        self._starts = np.array([p.t0 for p in self.pieces])

    # -- dynamics
    def _command(self, piece_phase: Phase, frozen, t, r, v):
        s = piece_phase.t_end - t
        if frozen is None:
            return quartic_command(r, v, s, piece_phase.r_t, piece_phase.v_t, piece_phase.a_t)
        j, q = frozen
        s = np.asarray(s, dtype=np.float64).reshape(-1, 1)
        return piece_phase.a_t - j * s + 0.5 * q * s**2

    def _force(self, phase, frozen, t, r, v, m):
        """Specific force in pf (N, 3), clipped to max thrust; r, v (N, 3), m (N,)."""
        a = self._command(phase, frozen, t, r, v)
        f = a - gravity(r, body=self.body, j2=self.j2) + 2.0 * _omega_cross(v) + _omega_cross(
            _omega_cross(r)
        )
        fmax = self.vehicle.max_thrust_n / np.asarray(m).reshape(-1, 1)
        fn = np.linalg.norm(f, axis=1, keepdims=True)
        return np.where(fn > fmax, f * fmax / np.maximum(fn, 1e-300), f)

    def _integrate(self, phase, ta, tb, y0, frozen) -> _Piece:
        isp_g0 = self.vehicle.isp_s * G0
        body, j2 = self.body, self.j2

        def rhs(t, y):
            r, v, m = y[None, :3], y[None, 3:6], y[6:7]
            f = self._force(phase, frozen, t, r, v, m)
            acc = gravity(r, body=body, j2=j2) + f - 2.0 * _omega_cross(v) - _omega_cross(
                _omega_cross(r)
            )
            return np.r_[v[0], acc[0], -m[0] * np.linalg.norm(f) / isp_g0]

        sol = solve_ivp(rhs, (ta, tb), y0, method="DOP853", rtol=RTOL, atol=ATOL, dense_output=True)
        if not sol.success:  # pragma: no cover
            raise ConfigError(f"powered descent integration failed in {phase.name}: {sol.message}")
        if sol.y[6, -1] < self.vehicle.dry_mass_kg:
            raise ConfigError(
                f"vehicle.mass_kg = {self.vehicle.mass_kg!r}: propellant exhausted during the "
                f"{phase.name} phase (mass {sol.y[6, -1]:.1f} kg < dry_mass_kg "
                f"{self.vehicle.dry_mass_kg!r}); expected more propellant, Isp or a gentler descent"
            )
        return _Piece(ta, tb, sol.sol, phase, frozen)

    # -- evaluation
    def eval_pf(self, t: ArrayLike):
        """Planet-fixed (r, v, f, m) at times t: (N, 3) x3 and (N,)."""
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        n = len(t)
        r, v, f, m = np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros(n)
        flying = t < self.t_touchdown
        idx = np.clip(np.searchsorted(self._starts, t, side="right") - 1, 0, len(self.pieces) - 1)
        for k in np.unique(idx[flying]):
            sel = flying & (idx == k)
            p = self.pieces[k]
            y = p.sol(np.clip(t[sel], p.t0, p.t1)).T
            r[sel], v[sel], m[sel] = y[:, :3], y[:, 3:6], y[:, 6]
            f[sel] = self._force(p.phase, p.frozen, t[sel], y[:, :3], y[:, 3:6], y[:, 6])
        rest = ~flying
        if rest.any():
            r[rest] = self.touchdown_pf
            m[rest] = self.final_mass_kg
            f[rest] = -gravity(self.touchdown_pf, body=self.body, j2=self.j2)[0] + _omega_cross(
                _omega_cross(self.touchdown_pf)
            )
        return r, v, f, m

    def eval(self, t):
        t = np.atleast_1d(np.asarray(t, dtype=np.float64))
        r, v, f, _ = self.eval_pf(t)
        r_i, v_i = pf_to_inertial(t, r, v)
        f_i = np.einsum("nij,nj->ni", rot_z(OMEGA_VEC[2] * t), f)
        return r_i, v_i, f_i

    def mass(self, t):
        return self.eval_pf(t)[3]

    def normal_i(self, t):
        return np.broadcast_to(self._normal, (np.size(t), 3)).copy()

    def breakpoints(self) -> list[float]:
        return [p.t_end for p in self.phases]

    def phase_at(self, t: float) -> str:
        """Name of the phase flown at time t ('touchdown' after landing)."""
        for p in self.phases:
            if t < p.t_end:
                return p.name
        return "touchdown"


def _to_pf(t0, r0_i, v0_i):
    from .orbits import inertial_to_pf

    return inertial_to_pf([t0], np.asarray(r0_i).reshape(1, 3), np.asarray(v0_i).reshape(1, 3))
