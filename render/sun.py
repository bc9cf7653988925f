"""The Sun as a Mitsuba emitter: a finite disk (correct penumbrae) or a point (directional).

Irradiance at normal incidence is ``E = 1361 W m^-2 / d_AU^2`` and the disk's angular
diameter ``0.533 deg / d_AU`` (lunarsim.frames).

The finite disk is the ``lunarsim_sun`` emitter (:func:`sun_disk_class`): a *distant cone* of
directions, i.e. Mitsuba's ``directional`` emitter whose direction is drawn per sample
uniformly in solid angle over the disk (angular radius ``theta = alpha / 2``), with weight
``E / (1 - sin^2(theta / 2))``. That is exactly a uniform disk of radiance

    L = E / (pi sin^2(theta))

at infinity (a uniform disk of angular radius ``theta`` delivers ``pi L sin^2(theta)`` to a
surface facing it, and ``L Omega = 2 E / (1 + cos theta)``), with no parallax and no float32
cone-pdf rounding. It is flagged like ``directional`` (delta direction, infinite), so the
``direct`` integrator with ``bsdf_samples = 0`` and the ``path`` integrator both treat every
sample as one shadow ray to a point of the disk; the shadow ray ends at twice the radius of
the scene's bounding sphere. Cost: the same as the point sun (measured within 5 % on a
2M-triangle patch; the former distant *sphere* area emitter cost +30-50 %, because every
escaping shadow ray also ran Embree's user-geometry callback for the sphere).

Sampling is written for float32: ``s = sqrt(u1) sin(theta / 2)`` gives the polar angle through
``sin(t) = 2 s sqrt(1 - s^2)`` and ``cos(t) = 1 - 2 s^2`` (never ``1 - cos`` of a tiny angle).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from lunarsim.errors import bad_value
from lunarsim.frames import (
    SOLAR_CONSTANT_W_M2,
    SUN_ANGULAR_DIAMETER_RAD,
    SiteFrame,
    direction_from_elevation_azimuth,
)

#: Nominal distance of the Sun used for ``emitter_dict``'s positions [m] (the emitter itself
#: is at infinity).
SUN_DISTANCE_M = 1e10
#: Ground-truth and terrain-probe rays stop here [m] (far beyond any patch).
SHADOW_RAY_MAX_M = 0.5 * SUN_DISTANCE_M
#: Name of the finite-disk emitter plugin.
SUN_PLUGIN_NAME = "lunarsim_sun"


@dataclass(frozen=True)
class Sun:
    """The Sun seen from a site.

    Attributes
    ----------
    direction_site : (3,) float64
        Unit vector towards the centre of the Sun, site (ENU) frame.
    irradiance_w_m2 : float
        Irradiance on a plane perpendicular to the beam [W m^-2].
    angular_diameter_rad : float
        Apparent diameter of the disk [rad].
    model : {"disk", "point"}
    """

    direction_site: NDArray[np.float64]
    irradiance_w_m2: float = SOLAR_CONSTANT_W_M2
    angular_diameter_rad: float = float(SUN_ANGULAR_DIAMETER_RAD)
    model: str = "disk"

    def __post_init__(self) -> None:
        d = np.asarray(self.direction_site, dtype=np.float64).reshape(-1)
        n = float(np.linalg.norm(d)) if d.shape == (3,) else 0.0
        if not (math.isfinite(n) and n > 0):
            raise bad_value("sun.direction_site", self.direction_site, "a finite non-zero 3-vector")
        object.__setattr__(self, "direction_site", d / n)
        if self.model not in ("disk", "point"):
            raise bad_value("illumination.sun_model", self.model, "'disk' or 'point'")
        if not (self.irradiance_w_m2 >= 0 and math.isfinite(self.irradiance_w_m2)):
            raise bad_value("sun.irradiance_w_m2", self.irradiance_w_m2, "a finite value >= 0")
        if not (0 < self.angular_diameter_rad < 0.5):
            raise bad_value("sun.angular_diameter_rad", self.angular_diameter_rad, "(0, 0.5) rad")

    # ---------------------------------------------------------------- constructors

    @classmethod
    def from_elevation_azimuth(
        cls, elevation_rad: float, azimuth_rad: float, *, distance_au: float = 1.0, model: str = "disk"
    ) -> Sun:
        """Sun at an elevation and azimuth (from north towards east) in the site frame."""
        return cls(
            direction_from_elevation_azimuth(elevation_rad, azimuth_rad),
            **_distance_terms(distance_au),
            model=model,
        )

    @classmethod
    def from_pf(
        cls, direction_pf: ArrayLike, site: SiteFrame, *, distance_au: float = 1.0, model: str = "disk"
    ) -> Sun:
        """Sun from a planet-fixed vector towards it (any length)."""
        d = site.vector_from_pf(np.asarray(direction_pf, dtype=np.float64).reshape(3))
        return cls(d, **_distance_terms(distance_au), model=model)

    @classmethod
    def from_config(cls, illumination, site: SiteFrame | None = None) -> Sun:
        """Sun of an :class:`~lunarsim.render.config.IlluminationConfig` (site needed for pf)."""
        il = illumination
        if il.sun_direction_pf is not None:
            if site is None:
                raise bad_value("illumination.sun_direction_pf", il.sun_direction_pf,
                                "a site frame to convert it (none given)")
            return cls.from_pf(il.sun_direction_pf, site, distance_au=il.sun_distance_au, model=il.sun_model)
        return cls.from_elevation_azimuth(
            il.sun_elevation, il.sun_azimuth, distance_au=il.sun_distance_au, model=il.sun_model
        )

    # ---------------------------------------------------------------- properties

    @property
    def elevation_rad(self) -> float:
        """Elevation of the disk centre above the site horizon [rad]."""
        return float(math.asin(max(-1.0, min(1.0, self.direction_site[2]))))

    @property
    def below_horizon(self) -> bool:
        """True when the whole disk is below the site's horizontal plane."""
        return self.elevation_rad < -0.5 * self.angular_diameter_rad

    @property
    def disk_radiance_w_m2_sr(self) -> float:
        """Uniform radiance of the disk that gives ``irradiance_w_m2`` [W m^-2 sr^-1]."""
        s = math.sin(0.5 * self.angular_diameter_rad)
        return self.irradiance_w_m2 / (math.pi * s * s)

    def direction_render(self) -> NDArray[np.float64]:
        """Direction towards the Sun in the render frame (a translated site frame)."""
        return self.direction_site.copy()

    # ---------------------------------------------------------------- Mitsuba

    def emitter_dict(self) -> dict:
        """Mitsuba scene-dict entry (pure function): ``lunarsim_sun`` disk or ``directional``.

        The disk entry is constructed by :func:`load_emitter` (Python plugin, not through
        ``mi.load_dict``); ``bsphere_*`` default to a unit sphere at the origin there.
        """
        if self.model == "point":
            return {
                "type": "directional",
                "direction": (-self.direction_site).tolist(),
                "irradiance": {"type": "spectrum", "value": float(self.irradiance_w_m2)},
            }
        return {
            "type": SUN_PLUGIN_NAME,
            "direction": self.direction_render().tolist(),
            "irradiance": float(self.irradiance_w_m2),
            "angular_diameter": float(self.angular_diameter_rad),
        }


_SUN_CLASSES: dict[str, type] = {}


def sun_disk_class(mi) -> type:
    """The ``lunarsim_sun`` emitter class of the active variant (see the module docstring).

    Properties: ``direction`` (towards the Sun, render frame), ``irradiance`` [W m^-2],
    ``angular_diameter`` [rad], ``bsphere_center`` / ``bsphere_radius`` (a sphere holding the
    scene [m]; shadow rays are ``2 max(radius, |p - center|)`` long).
    """
    key = mi.variant()
    if key in _SUN_CLASSES:
        return _SUN_CLASSES[key]
    import drjit as dr

    class SunDisk(mi.Emitter):
        """Uniform solar disk at infinity (delta-direction emitter per sample)."""

        def __init__(self, props):
            mi.Emitter.__init__(self, props)
            c = props.get("bsphere_center", mi.ScalarPoint3f(0.0))
            self.center = tuple(float(x) for x in c)
            self.radius = float(props.get("bsphere_radius", 1.0))
            self.m_flags = mi.EmitterFlags.DeltaDirection | mi.EmitterFlags.Infinite
            self.set_sun(np.array(props.get("direction"), dtype=np.float64).reshape(3),
                         float(props.get("irradiance")), float(props.get("angular_diameter")))

        def set_sun(self, direction, irradiance: float, angular_diameter: float) -> None:
            """Point the disk (render frame), set its irradiance [W m^-2] and diameter [rad].

            The values are opaque drjit variables, not kernel literals: a scene re-lit this
            way reuses its compiled kernels (and renders the bytes a new scene would).
            """
            d = np.asarray(direction, dtype=np.float64).reshape(3)
            d = d / np.linalg.norm(d)
            # Orthonormal frame around the Sun direction (float64, then float32).
            t = np.cross(d, [1.0, 0.0, 0.0] if abs(d[0]) < 0.9 else [0.0, 1.0, 0.0])
            t /= np.linalg.norm(t)
            b = np.cross(d, t)
            self.axes = tuple(tuple(float(x) for x in v) for v in (d, t, b))
            theta = 0.5 * float(angular_diameter)
            self.sin_half = math.sin(0.5 * theta)
            self.weight = float(irradiance) / (1.0 - self.sin_half**2)
            self._axes_jit = tuple(dr.opaque(mi.Vector3f, v) for v in self.axes)
            self._sin_half_jit = dr.opaque(mi.Float, self.sin_half)
            self._weight_jit = dr.opaque(mi.Float, self.weight)

        def sample_direction(self, it, sample, active=True):
            (d, t, b) = self._axes_jit
            s = dr.sqrt(sample.x) * self._sin_half_jit
            sin_t = 2.0 * s * dr.sqrt(dr.maximum(1.0 - s * s, 0.0))
            cos_t = 1.0 - 2.0 * s * s
            sp, cp = dr.sincos(2.0 * dr.pi * sample.y)
            w = d * cos_t + (t * cp + b * sp) * sin_t
            dist = 2.0 * dr.maximum(self.radius, dr.norm(it.p - mi.Point3f(*self.center)))
            ds = dr.zeros(mi.DirectionSample3f)
            ds.p = it.p + w * dist
            ds.n = -w
            ds.time = it.time
            ds.pdf = mi.Float(1.0)
            ds.delta = mi.Bool(True)
            ds.emitter = mi.EmitterPtr(self)
            ds.d = w
            ds.dist = dist
            return ds, mi.Spectrum(self._weight_jit)

        def pdf_direction(self, it, ds, active=True):
            return mi.Float(0.0)

        def eval_direction(self, it, ds, active=True):
            return mi.Spectrum(0.0)

        def eval(self, si, active=True):
            return mi.Spectrum(0.0)

        def sample_wavelengths(self, si, sample, active=True):
            return mi.Spectrum(1.0), mi.Spectrum(1.0)

        def sample_ray(self, time, sample1, sample2, sample3, active=True):
            return dr.zeros(mi.Ray3f), mi.Spectrum(0.0)

        def sample_position(self, ref, ds, active=True):
            return dr.zeros(mi.PositionSample3f), mi.Float(0.0)

        def bbox(self):
            return mi.ScalarBoundingBox3f()

        def traverse(self, callback):
            pass

        def parameters_changed(self, keys=None):
            pass

        def to_string(self):
            return f"SunDisk[direction={self.axes[0]}, weight={self.weight}, sin_half={self.sin_half}]"

    _SUN_CLASSES[key] = SunDisk
    return SunDisk


def load_emitter(mi, sun: Sun, probe_points_render: NDArray) -> Any:
    """Instantiate the Sun's Mitsuba object.

    Parameters
    ----------
    mi : module
    sun : Sun
    probe_points_render : (P, 3) float
        Render-frame points spanning the scene (e.g. its bounding-box corners): their
        bounding sphere bounds the disk emitter's shadow rays.

    Returns
    -------
    mitsuba.Emitter (``lunarsim_sun`` for the disk, ``directional`` for the point).
    """
    if sun.model == "point":
        return mi.load_dict(sun.emitter_dict())
    p = np.asarray(probe_points_render, dtype=np.float64).reshape(-1, 3)
    center = 0.5 * (p.min(axis=0) + p.max(axis=0))
    radius = float(np.max(np.linalg.norm(p - center, axis=1))) * 1.01 + 1.0
    props = mi.Properties()
    d = sun.emitter_dict()
    props["direction"] = mi.ScalarVector3f(*d["direction"])
    props["irradiance"] = d["irradiance"]
    props["angular_diameter"] = d["angular_diameter"]
    props["bsphere_center"] = mi.ScalarPoint3f(*(float(x) for x in center))
    props["bsphere_radius"] = radius
    # Constructed directly: Mitsuba's plugin lookup by name recovers from the missing C++
    # plugin through a C++ exception (see lunarsim.render.mitsuba_sensor.make_sensor).
    return sun_disk_class(mi)(props)


def same_sun(a: Sun, b: Sun) -> bool:
    """Whether two Suns are identical (direction, irradiance, diameter and model)."""
    return (a.model == b.model and a.irradiance_w_m2 == b.irradiance_w_m2
            and a.angular_diameter_rad == b.angular_diameter_rad
            and bool(np.array_equal(a.direction_site, b.direction_site)))


def relight(emitter: Any, sun: Sun) -> None:
    """Re-point a ``lunarsim_sun`` emitter made by :func:`load_emitter` at ``sun``.

    Goes through the values :func:`load_emitter` hands the constructor (the direction as
    float32, as ``mi.Properties`` stores it), so the emitter is the one a new
    ``load_emitter(mi, sun, ...)`` would give; its kernels are reused (opaque variables).

    Raises
    ------
    InputError
        ``sun`` is the point model (Mitsuba's ``directional``: build a new scene).
    """
    if sun.model != "disk" or not hasattr(emitter, "set_sun"):
        from lunarsim.errors import InputError

        raise InputError(f"illumination.sun_model = {sun.model!r}: only the 'disk' Sun can be re-lit in place")
    d = sun.emitter_dict()
    emitter.set_sun(np.asarray(d["direction"], dtype=np.float32).astype(np.float64), d["irradiance"],
                    d["angular_diameter"])


def _distance_terms(distance_au: float) -> dict:
    if not (math.isfinite(distance_au) and distance_au > 0):
        raise bad_value("illumination.sun_distance_au", distance_au, "a distance > 0 [AU]")
    return {
        "irradiance_w_m2": SOLAR_CONSTANT_W_M2 / distance_au**2,
        "angular_diameter_rad": float(SUN_ANGULAR_DIAMETER_RAD) / distance_au,
    }


def integrator_dict(bounces: int, model: str) -> dict:
    """Integrator for the sun: ``direct`` with emitter sampling only, or ``path`` for bounces.

    ``bounces = 1``: direct illumination only (``direct``, ``emitter_samples = 1``,
    ``bsdf_samples = 0``: shadow rays towards the disk/point only). ``bounces > 1``: the
    ``path`` integrator with ``max_depth = bounces + 1`` (interreflections inside craters).
    Emitters are hidden from camera rays (the Sun is never drawn into the image).
    """
    if int(bounces) != bounces or bounces < 1:
        raise bad_value("illumination.bounces", bounces, "an integer >= 1")
    if bounces == 1:
        return {"type": "direct", "emitter_samples": 1, "bsdf_samples": 0, "hide_emitters": True}
    return {"type": "path", "max_depth": int(bounces) + 1, "hide_emitters": True}
