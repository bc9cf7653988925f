"""Schema of ``nav.filter``: the error-state EKF of :mod:`lunarsim.nav.ekf`.

Kept in its own light module (pydantic only) so that ``nav.config`` -- and with it
``lunarsim.config`` -- imports without numpy/scipy work. Import it as
``from lunarsim.nav.ekf import FilterConfig``.
"""

from __future__ import annotations

from typing import Literal

from pydantic import Field, field_validator

from lunarsim.schema import Section

#: Sensor kinds that ``sensors_by_phase`` may enable.
SENSOR_KINDS = ("star_tracker", "altimeter", "crater", "relative")


class FilterConfig(Section):
    """Error-state EKF (Simard Bilodeau thesis ch. 8): updates, gating, propagation, delays.

    Process noise comes from the IMU model (``datasets`` :class:`ImuConfig`: ARW, VRW, bias
    instability and correlation time), not from this section.
    """

    crater_mode: Literal["tight", "loose", "off"] = "tight"
    """Crater absolute update: ``tight`` one line of sight per matched crater
    (:class:`CraterLosMeasurement`), ``loose`` the matcher's position fix
    (:class:`PositionFixMeasurement`); a record of the other kind is skipped (logged)."""
    crater_map_tie: Literal["repeated", "white"] = "repeated"
    """Tight crater update, the catalog (map-tie) error of a crater seen in several images:
    ``white`` treats it as fresh noise in every image (over-confident: a crater's catalog
    error is the same in every image, so consecutive fixes sharing craters have correlated
    errors); ``repeated`` gives the k-th accepted observation of a crater id the effective
    noise ``(k A + B)((k-1) A + B) / b`` (A the landmark part, B = b I the pixel part), so
    that k observations carry the information of their exact batch (the landmark error
    counted once; :meth:`lunarsim.nav.ekf.NavigationFilter._apply_crater`). Craters with
    ``crater_id < 0`` (unknown) are always first observations."""
    relative_mode: Literal["pseudo_absolute", "augmentation", "epipolar", "off"] = "epipolar"
    """Relative optical update from tracked features (:class:`FeatureMeasurement`)."""
    gate_probability: float = Field(0.999, gt=0.0, lt=1.0)
    """Chi-square innovation gate: an innovation whose NIS exceeds chi2.ppf(p, dof) is rejected
    (crater and feature updates gate each crater / track alone first)."""
    los_iterations: int = Field(3, ge=1, le=20)
    """Crater and feature line-of-sight batches are iterated EKF updates: relinearisation
    rounds (1: plain EKF). Needed when the prior position error is a sizeable fraction of the
    range (km errors at a few km): the plain linearisation then fails the batch gate."""
    los_convergence: float = Field(1e-3, ge=0.0)
    """The iterations stop once the iterate moved by less than this fraction of the prior
    1-sigma of every state since the previous round (0: always ``los_iterations`` rounds)."""
    propagation_dt_s: float = Field(0.1, gt=0.0, le=10.0)
    """Covariance propagation step [s]; the IMU samples in between are integrated one by one
    (nominal state) and grouped for the covariance. Also the output step."""
    bias_model: Literal["random_walk", "gauss_markov"] = "random_walk"
    """``random_walk``: biases are constant with a random-walk density 2 sigma^2 / tau from the
    bias instability (suits a turn-on bias plus a slow Gauss-Markov part, conservative for
    t > tau); ``gauss_markov``: first-order Gauss-Markov, the estimate decays to zero."""
    imu_error_states: list[Literal["scale_factor", "misalignment", "bias_gauss_markov"]] = Field(
        default_factory=lambda: ["scale_factor", "misalignment", "bias_gauss_markov"])
    """Optional IMU error states after the 15 core ones (the biases are always estimated):
    ``scale_factor`` 3 gyro + 3 accelerometer scale factors, ``misalignment`` 6 + 6
    off-diagonal entries of the sensors' error matrices (the truth model ``(I + E) truth +
    bias``, :class:`lunarsim.nav.imu_propagation.ImuErrorLayout`), random constants with a
    prior 1-sigma from ImuConfig (ppm, urad); ``bias_gauss_markov`` splits each bias as the
    truth has it: turn-on constant (the core states, then without random walk and
    ``bias_model`` unused) + 3 + 3 first-order Gauss-Markov states (bias instability,
    correlation time). Outputs and NEES use the total bias. Default all three: what the
    truth IMU has (without the matrices the bias states absorb ``E f`` and the bias NEES is
    inconsistent; a random walk standing for the Gauss-Markov part is conservative after a
    correlation time)."""
    scale_factor_inflation: float = Field(1.0, ge=0.0)
    """The scale-factor and misalignment errors (ImuConfig ppm / urad) that are *not* error
    states (``imu_error_states``) times the measured specific force / rate are added, times
    this factor, to the bias random-walk density over a 60 s correlation (0: off)."""
    max_delay_s: float = Field(2.0, ge=0.0)
    """History kept for late measurements (``t_available > t``): one older is skipped."""
    sensors_by_phase: dict[str, list[str]] = Field(default_factory=dict)
    """Phase name (``phase_at(t)``) -> enabled kinds among ``star_tracker``, ``altimeter``,
    ``crater``, ``relative``; a phase not listed enables all."""
    altimeter_normal: Literal["auto", "rays", "sphere"] = "auto"
    """Terrain plane of the altimeter (and feature-point) Jacobians: from two extra rays cast
    near the ray (``rays``), or the reference sphere's normal (``sphere``: exact when the
    filter's terrain is the sphere, one cast instead of three); ``auto``: ``sphere`` when
    ``run_filter`` gets no ``raycast`` (it then uses the sphere), else ``rays``."""
    altimeter_normal_offset_rad: float = Field(0.01, gt=0.0, le=0.2)
    """Angle of the two extra rays from the boresight [rad]."""
    max_features: int = Field(20, ge=1, le=100)
    """Most feature positions in the state (``augmentation``, ``pseudo_absolute`` Schmidt)."""
    feature_terrain_sigma_m: float = Field(1.0, ge=0.0)
    """1-sigma of the filter's terrain model along the local normal [m], added to a feature
    point initialised by ray casting (pseudo-absolute and augmentation)."""
    pseudo_absolute_correlation: Literal["schmidt", "inflate"] = "schmidt"
    """Pseudo-absolute mode, the feature points' correlation with the state: ``schmidt`` keeps
    the points as consider states (exact cross-covariances, never corrected; at most
    ``max_features``), ``inflate`` ignores it and inflates the points' own covariance
    (cheaper, over-confident)."""
    pseudo_absolute_inflation: float = Field(2.0, ge=1.0)
    """``inflate``: the covariance of a feature point (from the state covariance at its first
    sighting) is multiplied by this."""
    epipolar_min_baseline_m: float = Field(1.0, ge=0.0)
    """Epipolar mode: no update while the camera moved less than this between the images."""

    @field_validator("imu_error_states")
    @classmethod
    def _unique_states(cls, v: list[str]) -> list[str]:
        if len(set(v)) != len(v):
            raise ValueError(f"imu_error_states = {v!r}: a name appears twice")
        return v

    @field_validator("sensors_by_phase")
    @classmethod
    def _known_kinds(cls, v: dict[str, list[str]]) -> dict[str, list[str]]:
        for phase, kinds in v.items():
            bad = [k for k in kinds if k not in SENSOR_KINDS]
            if bad:
                raise ValueError(f"sensors_by_phase[{phase!r}] = {bad!r}: expected kinds among {SENSOR_KINDS}")
        return v
