"""Reflectance equations (numpy reference) against independent evaluations; no Mitsuba."""

from __future__ import annotations

import math

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.render import photometry as ph
from lunarsim.render.albedo import albedo_at, albedo_at_latlon, mare_weight
from lunarsim.render.photometry_config import AlbedoMapConfig, HapkeConfig, PhotometryConfig

DEFAULT = dict(w=0.21, b=0.29, c=0.39, theta_bar=math.radians(20.0), B0=2.01, h=0.07,
               phase="legendre2")
BRIGHT = dict(w=0.6, b=0.25, c=0.4, theta_bar=math.radians(30.0), B0=1.0, h=0.05, phase="hg2")
BRIGHT_CFG = HapkeConfig(w=0.6, phase="hg2", b=0.25, c=0.4, theta_bar_deg=30.0, B0=1.0, h=0.05)


# --------------------------------------------------------------------------- independent H
def h_exact(mu: np.ndarray, w: float, n: int = 160, iters: int = 4000) -> np.ndarray:
    """Chandrasekhar's isotropic H by fixed-point iteration of its integral equation
    1/H(mu) = sqrt(1 - w) + w/2 int_0^1 mu' H(mu') / (mu + mu') dmu'."""
    x, c = np.polynomial.legendre.leggauss(n)
    x, c = 0.5 * (x + 1.0), 0.5 * c
    gamma = math.sqrt(1.0 - w)
    H = np.ones(n)
    for _ in range(iters):
        new = 1.0 / (gamma + 0.5 * w * np.sum(c * x * H / (x[:, None] + x), axis=1))
        if np.max(np.abs(new - H)) < 1e-13:
            break
        H = new
    mu = np.atleast_1d(np.asarray(mu, np.float64))
    return 1.0 / (gamma + 0.5 * w * np.sum(c * x * H / (mu[:, None] + x), axis=1))


@pytest.mark.parametrize("w", [0.1, 0.5, 0.9])
def test_exact_h_solver_obeys_zeroth_moment_identity(w):
    # int_0^1 H dmu = 2/w (1 - sqrt(1 - w)) exactly (Chandrasekhar 1960).
    x, c = np.polynomial.legendre.leggauss(200)
    x, c = 0.5 * (x + 1.0), 0.5 * c
    assert np.sum(c * h_exact(x, w)) == pytest.approx(2.0 / w * (1.0 - math.sqrt(1.0 - w)), rel=2e-4)


@pytest.mark.parametrize("w", [0.05, 0.3, 0.7, 0.95, 0.99])
def test_hapke_2002_h_within_1_percent_of_exact(w):
    mu = np.linspace(0.0, 1.0, 41)
    approx, exact = ph.h_function(mu, w), h_exact(mu, w)
    assert np.max(np.abs(approx / exact - 1.0)) < 0.01
    assert approx[0] == pytest.approx(1.0)


@pytest.mark.parametrize("kind", ["hg2", "legendre2"])
def test_phase_functions_normalised_and_backscattering(kind):
    g = np.linspace(0.0, np.pi, 20001)
    for b, c in [(0.29, 0.39), (0.2, 0.4), (0.5, -0.3), (0.0, 0.0)]:
        p = ph.phase_function(g, b, c, kind)
        integral = 0.5 * np.trapezoid(p * np.sin(g), g)  # (1/4pi) int p dOmega
        assert integral == pytest.approx(1.0, rel=1e-6)
    assert ph.phase_function(0.0, 0.3, 0.5, kind) > ph.phase_function(np.pi, 0.3, 0.5, kind)
    assert float(ph.legendre2_phase(0.0, 0.29, 0.39)) == pytest.approx(1.68)  # HV87 p(0)


# --------------------------------------------------------------------------- independent r
def hapke_scalar(i, e, psi, g, w, b, c, theta_bar, B0, h, phase):
    """Hapke 1984 r(i, e, g) evaluated in plain scalar math (case split written out)."""
    t = math.tan(theta_bar)
    chi = 1.0 / math.sqrt(1.0 + math.pi * t * t)

    def E1(x):
        return math.exp(-2.0 / (math.pi * t * math.tan(x))) if x > 0 else 0.0

    def E2(x):
        return math.exp(-1.0 / (math.pi * t * t * math.tan(x) ** 2)) if x > 0 else 0.0

    def eta(x):
        return chi * (math.cos(x) + math.sin(x) * t * E2(x) / (2.0 - E1(x)))

    fpsi = math.exp(-2.0 * math.tan(psi / 2.0))
    s2 = math.sin(psi / 2.0) ** 2
    if i <= e:
        den = 2.0 - E1(e) - (psi / math.pi) * E1(i)
        mu0e = chi * (math.cos(i) + math.sin(i) * t * (math.cos(psi) * E2(e) + s2 * E2(i)) / den)
        mue = chi * (math.cos(e) + math.sin(e) * t * (E2(e) - s2 * E2(i)) / den)
        S = mue / eta(e) * math.cos(i) / eta(i) * chi / (1.0 - fpsi + fpsi * chi * math.cos(i) / eta(i))
    else:
        den = 2.0 - E1(i) - (psi / math.pi) * E1(e)
        mu0e = chi * (math.cos(i) + math.sin(i) * t * (E2(i) - s2 * E2(e)) / den)
        mue = chi * (math.cos(e) + math.sin(e) * t * (math.cos(psi) * E2(i) + s2 * E2(e)) / den)
        S = mue / eta(e) * math.cos(i) / eta(i) * chi / (1.0 - fpsi + fpsi * chi * math.cos(e) / eta(e))
    gam = math.sqrt(1.0 - w)
    r0 = (1.0 - gam) / (1.0 + gam)

    def H(x):
        return 1.0 / (1.0 - w * x * (r0 + (1.0 - 2.0 * r0 * x) / 2.0 * math.log((1.0 + x) / x)))

    if phase == "hg2":
        p = ((1 + c) / 2 * (1 - b * b) / (1 - 2 * b * math.cos(g) + b * b) ** 1.5
             + (1 - c) / 2 * (1 - b * b) / (1 + 2 * b * math.cos(g) + b * b) ** 1.5)
    else:
        p = 1 + b * math.cos(g) + c * (3 * math.cos(g) ** 2 - 1) / 2
    B = B0 / (1.0 + math.tan(g / 2.0) / h)
    return w / (4 * math.pi) * mu0e / (mu0e + mue) * ((1 + B) * p + H(mu0e) * H(mue) - 1.0) * S


def geometry(i_deg, e_deg, psi_deg):
    i, e, psi = (math.radians(v) for v in (i_deg, e_deg, psi_deg))
    cg = math.cos(i) * math.cos(e) + math.sin(i) * math.sin(e) * math.cos(psi)
    return i, e, psi, math.acos(cg)


GEOMETRIES = [(30, 0.5, 0), (30, 60, 0), (60, 30, 45), (10, 70, 180), (75, 20, 120),
              (45, 45, 90), (5, 5, 170), (80, 80, 10), (0.5, 40, 60), (65, 64, 3)]


@pytest.mark.parametrize("params", [DEFAULT, BRIGHT])
@pytest.mark.parametrize("geo", GEOMETRIES)
def test_hapke_matches_scalar_evaluation(geo, params):
    i, e, psi, g = geometry(*geo)
    ref = hapke_scalar(i, e, psi, g, **params)
    assert ph.hapke_r(i, e, g, psi, **params) == pytest.approx(ref, rel=1e-10)


def test_hapke_smooth_limit_is_1981_form():
    i, e, psi, g = geometry(40, 25, 70)
    p = dict(DEFAULT, theta_bar=0.0)
    w = p["w"]
    mu0, mu = math.cos(i), math.cos(e)
    closed = (w / (4 * math.pi) * mu0 / (mu0 + mu)
              * ((1 + ph.shoe(g, p["B0"], p["h"])) * ph.legendre2_phase(g, p["b"], p["c"])
                 + ph.h_function(mu0, w) * ph.h_function(mu, w) - 1))
    assert ph.hapke_r(i, e, g, psi, **p) == pytest.approx(float(closed), rel=1e-12)
    # Continuity: a tiny roughness changes almost nothing.
    tiny = ph.hapke_r(i, e, g, psi, **dict(p, theta_bar=1e-3))
    assert tiny == pytest.approx(float(closed), rel=1e-3)


def test_roughness_darkens_limb_and_is_neutral_at_normal():
    # i = e = 0: mu0e = mue = chi and S = 1 (Hapke 1984).
    mu0e, mue, S = ph.hapke_roughness(0.0, 0.0, 0.0, math.radians(25.0))
    chi = 1.0 / math.sqrt(1.0 + math.pi * math.tan(math.radians(25.0)) ** 2)
    assert float(mu0e) == pytest.approx(chi) and float(mue) == pytest.approx(chi)
    assert float(S) == pytest.approx(1.0)
    # Shadowing at grazing incidence lowers S below 1.
    assert float(ph.hapke_roughness(math.radians(80), math.radians(10), math.pi / 2, 0.4)[2]) < 0.9


# --------------------------------------------------------------------------- reciprocity
def _brdfs(config):
    def f(i, e, g, psi):
        return ph.brdf(config, i, e, g, psi)
    return f


@pytest.mark.parametrize("model", ["hapke", "lunar_lambert", "lommel_seeliger", "lambert"])
def test_reciprocity(model):
    rng = np.random.default_rng(1)
    i, e = rng.uniform(0, 1.5, 200), rng.uniform(0, 1.5, 200)
    psi = rng.uniform(0, np.pi, 200)
    g = np.arccos(np.cos(i) * np.cos(e) + np.sin(i) * np.sin(e) * np.cos(psi))
    for hp in (HapkeConfig(), BRIGHT_CFG):
        f = _brdfs(PhotometryConfig(model=model, hapke=hp))
        np.testing.assert_allclose(f(i, e, g, psi), f(e, i, g, psi), rtol=1e-10)


# --------------------------------------------------------------------------- energy
def hemispherical_albedo(brdf_fn, i: float, n_mu: int = 96, n_phi: int = 256) -> float:
    """int f cos(e) dOmega over the upper hemisphere (Gauss-Legendre in mu x midpoint in phi)."""
    x, c = np.polynomial.legendre.leggauss(n_mu)
    mu, cw = 0.5 * (x + 1.0), 0.5 * c
    phi = (np.arange(n_phi) + 0.5) * np.pi / n_phi  # psi in [0, pi]; symmetric
    MU, PSI = np.meshgrid(mu, phi, indexing="ij")
    e = np.arccos(MU)
    g = np.arccos(np.clip(math.cos(i) * MU + math.sin(i) * np.sin(e) * np.cos(PSI), -1, 1))
    f = brdf_fn(np.full_like(e, i), e, g, PSI)
    return float(2.0 * np.sum(cw[:, None] * MU * f) * (np.pi / n_phi))


def test_albedo_integration_exact_for_lambert_and_lommel_seeliger():
    for i in (0.0, 0.6, 1.2, 1.5):
        lam = hemispherical_albedo(_brdfs(PhotometryConfig(model="lambert")), i)
        assert lam == pytest.approx(0.12, rel=1e-6)
        ls = hemispherical_albedo(_brdfs(PhotometryConfig(model="lommel_seeliger")), i)
        mu0 = math.cos(i)
        assert ls == pytest.approx(4 * 0.12 * (1 - mu0 * math.log((1 + mu0) / mu0)), rel=1e-4)


@pytest.mark.parametrize("w", [0.2, 0.6, 0.95])
def test_hapke_isotropic_albedo_is_one_minus_gamma_h(w):
    # Smooth, isotropic phase, no opposition: A(mu0) = 1 - sqrt(1 - w) H(mu0) exactly for the
    # exact H; with the 2002 approximation (H within 1 %) it stays within ~2 %.
    cfg = PhotometryConfig(hapke=HapkeConfig(w=w, b=0.0, c=0.0, theta_bar_deg=0.0, B0=0.0))
    assert cfg.hapke.phase == "legendre2"  # b = c = 0: isotropic
    for i in (0.1, 0.8, 1.3):
        a = hemispherical_albedo(_brdfs(cfg), i)
        assert a == pytest.approx(1.0 - math.sqrt(1.0 - w) * float(h_exact(math.cos(i), w)[0]), rel=0.025)


@pytest.mark.parametrize("model", ["hapke", "lunar_lambert", "lommel_seeliger", "lambert"])
def test_energy_bound(model):
    hps = [HapkeConfig(), HapkeConfig(w=0.9, phase="hg2", b=0.25, c=0.4, theta_bar_deg=25.0, B0=1.0, h=0.06),
           HapkeConfig(w=0.9, b=0.5, c=0.5, theta_bar_deg=10.0, B0=1.0, h=0.06)]
    for hp in hps:
        cfg = PhotometryConfig(model=model, hapke=hp)
        for i in (0.0, 0.5, 1.0, 1.4, 1.55):
            a = hemispherical_albedo(_brdfs(cfg), i)
            assert 0.0 < a <= 1.0


# --------------------------------------------------------------------------- lunar-Lambert
def test_mcewen_L_polynomial():
    assert float(ph.mcewen_L(0.0)) == 1.0
    g = math.radians(30.0)
    assert float(ph.mcewen_L(g)) == pytest.approx(1 - 0.019 * 30 + 2.42e-4 * 900 - 1.46e-6 * 27000)
    gs = np.radians(np.linspace(0, 180, 181))
    L = ph.mcewen_L(gs)
    assert np.all((L >= 0) & (L <= 1)) and np.all(np.diff(L[:100]) < 0)


def test_lunar_lambert_limits_and_radiance_factor():
    mu0, mu = np.array([0.9, 0.3]), np.array([0.5, 0.95])
    ls = ph.lunar_lambert_brdf(mu0, mu, albedo=0.1, L=1.0)
    np.testing.assert_allclose(ls, 2 * 0.1 / (np.pi * (mu0 + mu)))
    np.testing.assert_allclose(ph.lunar_lambert_brdf(mu0, mu, albedo=0.1, L=0.0), 0.1 / np.pi)
    # McEwen's form: RADF = A [2 L mu0/(mu0 + mu) + (1 - L) mu0].
    f = ph.lunar_lambert_brdf(mu0, mu, albedo=0.1, L=0.4)
    np.testing.assert_allclose(ph.radiance_factor(f, mu0), 0.1 * (0.8 * mu0 / (mu0 + mu) + 0.6 * mu0))
    assert np.all(ph.lunar_lambert_brdf([-0.1, 0.5, 0.0], [0.5, -0.2, 0.7], albedo=0.1, L=0.5) == 0)


def test_below_horizon_is_zero_and_grazing_finite():
    i = np.array([1.7, 0.3, 2.5, np.pi / 2, 0.0, np.pi / 2 - 1e-9, np.pi / 2 - 1e-9])
    e = np.array([0.3, 1.9, 2.5, 0.0, np.pi / 2, np.pi / 2 - 1e-9, np.pi / 2 - 1e-9])
    psi = np.array([0.5, 0.0, 0.0, np.pi, 0.0, np.pi, 0.0])
    g = np.array([2.0, 2.2, 0.0, np.pi / 2, np.pi / 2, np.pi - 2e-9, 0.0])
    for model in ("hapke", "lunar_lambert", "lommel_seeliger", "lambert"):
        f = ph.brdf(PhotometryConfig(model=model), i, e, g, psi)
        r = f * np.maximum(np.cos(i), 0.0)  # L / J stays finite (f itself may diverge: LS)
        assert np.all(np.isfinite(r)) and np.all(f[:3] == 0.0)
        assert np.all((r >= 0.0) & (r < 1.0))


def test_angles_from_vectors():
    n = np.array([0.0, 0.0, 1.0])
    s = np.array([math.sin(0.5), 0.0, math.cos(0.5)])
    v = np.array([0.0, math.sin(0.7), math.cos(0.7)])
    i, e, g, psi = ph.angles(n, s, v)
    assert float(i) == pytest.approx(0.5) and float(e) == pytest.approx(0.7)
    assert float(psi) == pytest.approx(np.pi / 2)
    assert float(g) == pytest.approx(math.acos(math.cos(0.5) * math.cos(0.7)))


# --------------------------------------------------------------------------- config / dict
def test_config_defaults_and_shorthand():
    cfg = PhotometryConfig()
    assert cfg.model == "hapke" and cfg.hapke.w == 0.21
    assert PhotometryConfig.model_validate("lunar_lambert").model == "lunar_lambert"
    with pytest.raises(ValueError, match="L"):
        PhotometryConfig(lunar_lambert={"L": 1.5})
    with pytest.raises(ValueError):
        PhotometryConfig(model="phong")
    with pytest.raises(ValueError):
        HapkeConfig(w=1.2)
    with pytest.raises(ValueError, match="negative"):
        HapkeConfig(b=0.9, c=-0.5)  # p(pi) = 1 - 0.9 - 0.5 < 0
    with pytest.raises(ValueError, match="hg2"):
        HapkeConfig(phase="hg2", b=-0.2)


def test_bsdf_dict_templates():
    d = ph.bsdf_dict(PhotometryConfig())
    assert d["type"] == "hapke" and d["theta_bar"] == pytest.approx(math.radians(20))
    tex = {"type": "mesh_attribute", "name": ph.VERTEX_ALBEDO}
    assert ph.bsdf_dict(PhotometryConfig(model="lommel_seeliger"), albedo_scale=tex)["L"] == 1.0
    assert ph.bsdf_dict(PhotometryConfig(model="lunar_lambert"))["L"] == -1.0
    lam = ph.bsdf_dict(PhotometryConfig(model="lambert"), albedo_scale=tex)
    assert lam["type"] == "diffuse" and lam["reflectance"]["scale"] == pytest.approx(0.12)


# --------------------------------------------------------------------------- albedo map
def fibonacci_sphere(n: int) -> np.ndarray:
    k = np.arange(n) + 0.5
    z = 1 - 2 * k / n
    phi = k * math.pi * (3 - math.sqrt(5))
    r = np.sqrt(1 - z * z)
    return 1737.4e3 * np.stack([r * np.cos(phi), r * np.sin(phi), z], axis=1)


def test_albedo_map_deterministic_bounded_and_mare_fraction():
    pts = fibonacci_sphere(20000)
    cfg = AlbedoMapConfig(detail_amplitude=0.0)
    a = albedo_at(pts, seed=7, config=cfg)
    np.testing.assert_array_equal(a, albedo_at(pts, seed=7, config=cfg))
    assert not np.allclose(a, albedo_at(pts, seed=8, config=cfg))
    assert np.all((a >= cfg.mare_scale - 1e-12) & (a <= cfg.highland_scale + 1e-12))
    m = mare_weight(pts, seed=7, config=cfg)
    assert np.mean(m > 0.5) == pytest.approx(cfg.mare_fraction, abs=0.12)
    # Independent of height (radial projection) and of the order / subset of points.
    np.testing.assert_allclose(albedo_at(pts[:50] * 1.01, seed=7, config=cfg), a[:50], rtol=1e-12)
    np.testing.assert_allclose(albedo_at(pts[::-1][:50], seed=7, config=cfg), a[::-1][:50], rtol=1e-12)


def test_albedo_map_smooth_and_band_limited():
    assert AlbedoMapConfig().detail_amplitude == 0.0  # geology, not noise, by default
    cfg = AlbedoMapConfig(detail_amplitude=0.05)
    lat = np.full(2001, 0.1)
    lon = 0.2 + np.arange(2001) * 1.0 / 1737.4e3  # 1 m steps along a parallel
    a = albedo_at_latlon(lat, lon, seed=3, config=cfg)
    assert np.max(np.abs(np.diff(a))) < 0.02  # smallest octave ~3 m: smooth at 1 m
    coarse = albedo_at_latlon(lat, lon, seed=3, config=cfg, resolution_m=100.0)
    assert np.max(np.abs(np.diff(coarse))) < 0.002  # no detail below 200 m
    assert np.std(coarse) < np.std(a)
    off = albedo_at_latlon(lat, lon, seed=3, config=cfg.model_copy(update={"enabled": False}))
    np.testing.assert_array_equal(off, 1.0)
    with pytest.raises(InputError, match="points_pf"):
        albedo_at(np.zeros((3, 2)), seed=1)


def test_vertex_albedo_agrees_across_patches():
    """The same ground point gets the same albedo from any patch (no seams)."""
    from lunarsim.frames import SiteFrame, pf_to_latlon
    from lunarsim.render.albedo import vertex_albedo

    a = SiteFrame.at_latlon(0.3, 1.1)
    b = SiteFrame.at_latlon(0.3 + 500.0 / 1737.4e3, 1.1 + 300.0 / 1737.4e3)
    rng = np.random.default_rng(0)
    pts_a = np.column_stack([rng.uniform(-800, 800, (300, 2)), rng.uniform(-50, 50, 300)])
    pts_b = b.from_pf(a.to_pf(pts_a))
    va = vertex_albedo(pts_a, a, seed=42, resolution_m=2.0)
    vb = vertex_albedo(pts_b, b, seed=42, resolution_m=2.0)
    assert va.dtype == np.float32 and va.shape == (300,)
    np.testing.assert_allclose(va, vb, rtol=1e-5)
    lat, lon, _ = pf_to_latlon(a.to_pf(pts_a), radius_m=1737.4e3)
    np.testing.assert_allclose(albedo_at_latlon(lat, lon, seed=42, resolution_m=2.0), va, rtol=1e-5)


def test_vertex_albedo_fast_path_matches_float64_on_a_large_patch():
    """float32 relative-phase evaluation (vertex_albedo) = float64 albedo_at to 1e-5 over 8 km."""
    from lunarsim.frames import SiteFrame
    from lunarsim.render.albedo import vertex_albedo

    site = SiteFrame.at_latlon(-0.2, 2.5)
    xs = np.linspace(-4000.0, 4000.0, 161)
    gx, gy = np.meshgrid(xs, xs)
    v = np.column_stack([gx.ravel(), gy.ravel(), -(gx.ravel() ** 2 + gy.ravel() ** 2) / (2 * 1737.4e3)])
    for res in (2.0, 8.0):
        fast = vertex_albedo(v, site, seed=5, resolution_m=res)
        exact = albedo_at(site.to_pf(v), seed=5, resolution_m=res)
        np.testing.assert_allclose(fast, exact, rtol=1e-5)
        assert np.std(exact) > 1e-3  # the map does vary over the patch
    # a shifted sub-patch (other centroid) gives the same values at the same points
    sub = v[(np.abs(v[:, 0] - 2000) < 500) & (np.abs(v[:, 1] + 1500) < 500)]
    np.testing.assert_allclose(vertex_albedo(sub, site, seed=5, resolution_m=2.0),
                               albedo_at(site.to_pf(sub), seed=5, resolution_m=2.0), rtol=1e-5)
