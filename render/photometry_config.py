"""Schema of the ``render.photometry`` section: reflectance model, its parameters, albedo map.

Defaults and their sources
--------------------------
Hapke (1984 form; see :mod:`lunarsim.render.photometry` for the equations):
    ``w = 0.21, h = 0.07, B0 = 2.01, theta_bar_deg = 20`` and the two-term *Legendre* phase
    function ``p(g) = 1 + b cos g + c (3 cos^2 g - 1) / 2`` with ``b = 0.29, c = 0.39``
    (``p(0) = 1.68``) - the whole-disk lunar solution of Helfenstein & Veverka (1987),
    "Photometric properties of lunar terrains derived from Hapke's equation", Icarus 72,
    342-357. (Cross-check: Hapke's geometric albedo ``w/8 [(1 + B0) p(0) - 1] + r0/2 +
    r0^2/6`` gives 0.137 with these values, the Moon's visual geometric albedo being
    ~0.12-0.14; the same constants are used by the PreviSat lunar-magnitude code.) B0 > 1 is
    what fits of the shadow-hiding form to the Moon give (the coherent-backscatter surge is
    folded in). ``phase: hg2`` selects the two-term Henyey-Greenstein function of Hapke
    (2012) / Sato et al. (2014) instead, with its own (b, c) meaning.
Lunar-Lambert (McEwen 1991, Icarus 92, 298-311):
    ``albedo = 0.12`` (a mid-range normal albedo of lunar regolith, REFERENCE.md: 0.07-0.15)
    and the phase-dependent limb-darkening parameter
    ``L(g) = 1 - 0.019 g + 2.42e-4 g^2 - 1.46e-6 g^3`` (g in degrees; McEwen 1996, LPSC 27,
    "A precise lunar photometric function"; the same polynomial as USGS ISIS's
    ``LunarLambertMcEwen``), clamped to [0, 1] (it turns negative beyond g ~ 107 deg, where
    the polynomial is outside its fitted range).
Albedo map (maria vs highlands):
    maria are darker than highlands: normal albedo ~0.07-0.10 vs ~0.11-0.18 (REFERENCE.md);
    the default multipliers 0.7 / 1.2 around the mean give a highland/mare contrast of 1.7.
    About 16 % of the lunar surface is mare (31 % of the near side); ``mare_fraction = 0.3``
    is a project assumption.
"""

from __future__ import annotations

import math
from typing import Literal

from pydantic import Field, model_validator

from lunarsim.schema import Section

#: Reflectance models the renderer knows.
PHOTOMETRY_MODELS = ("hapke", "lunar_lambert", "lommel_seeliger", "lambert")


class HapkeConfig(Section):
    """Hapke (1984) parameters: single scattering, 2-term phase function, roughness, SHOE."""

    w: float = Field(0.21, gt=0.0, lt=1.0)
    """Single-scattering albedo."""
    phase: Literal["legendre2", "hg2"] = "legendre2"
    """legendre2: p = 1 + b cos g + c P2(cos g); hg2: two-term Henyey-Greenstein."""
    b: float = Field(0.29, ge=-1.0, le=1.0)
    """legendre2: first Legendre coefficient; hg2: lobe width in [0, 1)."""
    c: float = Field(0.39, ge=-1.0, le=1.0)
    """legendre2: second Legendre coefficient; hg2: backscatter weight (the backward lobe
    has weight (1 + c) / 2)."""
    theta_bar_deg: float = Field(20.0, ge=0.0, le=60.0)
    """Macroscopic roughness: mean slope angle of unresolved facets."""
    B0: float = Field(2.01, ge=0.0, le=3.0)
    """Shadow-hiding opposition surge amplitude."""
    h: float = Field(0.07, gt=0.0, le=2.0)
    """Shadow-hiding opposition surge angular width parameter."""

    @property
    def theta_bar(self) -> float:
        """Macroscopic roughness [rad]."""
        return math.radians(self.theta_bar_deg)

    @model_validator(mode="after")
    def _check_phase(self):
        if self.phase == "hg2" and not (0.0 <= self.b < 1.0):
            raise ValueError(f"b = {self.b!r}: expected 0 <= b < 1 for phase = 'hg2'")
        if self.phase == "legendre2":
            # p(x) = 1 - c/2 + b x + 3c/2 x^2 must stay positive on [-1, 1].
            xs = [-1.0, 1.0] + ([-self.b / (3.0 * self.c)] if self.c > 0 else [])
            pmin = min(1.0 - 0.5 * self.c + self.b * x + 1.5 * self.c * x * x
                       for x in xs if -1.0 <= x <= 1.0)
            if pmin <= 0.0:
                raise ValueError(
                    f"(b, c) = ({self.b!r}, {self.c!r}): the Legendre phase function goes "
                    "negative; expected p(g) > 0 for all g")
        return self


class LunarLambertConfig(Section):
    """McEwen (1991) lunar-Lambert: RADF = A [2 L mu0 / (mu0 + mu) + (1 - L) mu0]."""

    albedo: float = Field(0.12, gt=0.0, le=1.0)
    """Normal-albedo-like factor A (RADF at i = e = g = 0)."""
    L: float | Literal["mcewen1996"] = "mcewen1996"
    """Limb-darkening weight in [0, 1] (1: Lommel-Seeliger, 0: Lambert) or 'mcewen1996'
    for the phase-dependent polynomial L(g)."""

    @model_validator(mode="after")
    def _check_L(self):
        if not isinstance(self.L, str) and not (0.0 <= self.L <= 1.0):
            raise ValueError(f"L = {self.L!r}: expected a number in [0, 1] or 'mcewen1996'")
        return self


class AlbedoMapConfig(Section):
    """Procedural maria/highland albedo multiplier as a function of planet-fixed position."""

    enabled: bool = True
    mare_scale: float = Field(0.7, gt=0.0, le=5.0)
    """Multiplier of w (Hapke) or A (lunar-Lambert, Lambert) inside maria."""
    highland_scale: float = Field(1.2, gt=0.0, le=5.0)
    """Multiplier in the highlands."""
    mare_fraction: float = Field(0.3, ge=0.0, le=1.0)
    """Fraction of the surface that is mare (sets the noise threshold)."""
    feature_size_km: float = Field(300.0, gt=0.0, le=10000.0)
    """Wavelength of the largest maria/highland noise octave."""
    edge_width: float = Field(0.15, gt=0.0, le=5.0)
    """Width of the mare/highland transition in units of the noise standard deviation."""
    detail_amplitude: float = Field(0.0, ge=0.0, lt=1.0)
    """Relative amplitude of an isotropic small-scale albedo texture (random plane waves;
    default 0: the brightness variations come from geology, the mare/highland units and the
    crater maturity of ``terrain.maturity``)."""
    detail_size_m: float = Field(200.0, gt=0.0)
    """Wavelength of the largest small-scale texture octave."""
    octaves: int = Field(6, ge=1, le=16)
    """Octaves of each noise field (each halves the wavelength)."""

    @property
    def feature_size_m(self) -> float:
        return 1e3 * self.feature_size_km


class PhotometryConfig(Section):
    """Reflectance of the terrain (``render.photometry``).

    A bare model name (``photometry: hapke``) is accepted as short for ``{model: hapke}``.
    """

    model: Literal["hapke", "lunar_lambert", "lommel_seeliger", "lambert"] = "hapke"
    """hapke: Hapke 1984; lunar_lambert: McEwen 1991; lommel_seeliger: lunar-Lambert with
    L = 1; lambert: lunar-Lambert with L = 0 (Mitsuba's built-in ``diffuse``, reflectance
    = lunar_lambert.albedo)."""
    hapke: HapkeConfig = Field(default_factory=HapkeConfig)
    lunar_lambert: LunarLambertConfig = Field(default_factory=LunarLambertConfig)
    albedo_map: AlbedoMapConfig = Field(default_factory=AlbedoMapConfig)

    @model_validator(mode="before")
    @classmethod
    def _from_name(cls, data):
        if isinstance(data, str):
            return {"model": data}
        return data
