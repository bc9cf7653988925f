"""Crater morphometry measured on stamped DEMs against the published relations."""

import numpy as np
import pytest

from lunarsim.terrain import World
from lunarsim.terrain import analysis as A
from lunarsim.terrain import craters as morph

ISOLATED = {"relief": {"enabled": False}, "boulders": {"enabled": False}, "maturity": {"enabled": False}}


def _world(degradation=False, seed=1):
    return World({**ISOLATED, "craters": {"degradation": degradation}}, seed)


def _single(w, d_m, age_gyr=0.0, cells=60, extent=10.0, axis_ratio=1.0):
    pop = w.make_population([0.0], [0.0], [d_m], [age_gyr], axis_ratio=axis_ratio)
    p = w.patch((0.0, 0.0), extent * d_m, d_m / cells, population=pop)
    return p, p.catalog


def _measure(p, cat, rho_max=4.9):
    """DEM depth and rim height above the far surroundings (rho 4.5-4.9, beyond the ejecta),
    from the azimuthally averaged profile (crest = its maximum over rho 0.6-2)."""
    rho, prof = A.radial_profile(p, cat, 0, rho_step=0.02, rho_max=rho_max)
    mean = prof.mean(axis=0)
    band = (rho >= 0.6) & (rho <= 2.0)
    crest = mean[band].max()
    floor = mean[rho <= 0.5].min()
    far = mean[rho >= 4.5].mean()
    return crest - floor, crest - far, rho, mean


def _stopar_pike(d_m):
    if d_m < 400:
        ratio = [r for hi, r in ((10, 0.10), (40, 0.11), (100, 0.13), (200, 0.15), (400, 0.17)) if d_m < hi][0]
        depth = ratio * d_m
    else:
        depth = 196.0 * (d_m / 1000) ** 1.010
    return depth, depth * 36.0 / 196.0


@pytest.mark.parametrize("d_m", [5.0, 30.0, 150.0, 300.0, 1000.0, 8000.0])
def test_fresh_simple_craters_match_stopar_and_pike(d_m):
    depth, rim, _, _ = _measure(*_single(_world(), d_m))
    want_d, want_r = _stopar_pike(d_m)
    assert depth == pytest.approx(want_d, rel=0.05)
    assert rim == pytest.approx(want_r, rel=0.08)
    # Pike's own rim relation (0.036 D^1.014 km) holds within 5 % at and above 400 m
    if d_m >= 400:
        assert want_r == pytest.approx(36.0 * (d_m / 1000) ** 1.014, rel=0.05)


@pytest.mark.parametrize("d_m", [30e3, 60e3])
def test_fresh_complex_craters_floor_peak_terraces_and_pike(d_m):
    p, cat = _single(_world(), d_m, cells=60, extent=10.0)
    depth, rim, rho, mean = _measure(p, cat)
    want_d = 1044.0 * (d_m / 1000) ** 0.301
    want_r = 236.0 * (d_m / 1000) ** 0.399
    assert depth == pytest.approx(want_d, rel=0.10)
    assert rim == pytest.approx(want_r, rel=0.10)
    dk = d_m / 1000
    rho_f = 0.187 * dk**1.249 / dk
    peak_h = 32.0 * dk**0.9
    floor = (rho > 0.25) & (rho < 0.9 * rho_f)
    assert np.ptp(mean[floor]) < 0.03 * want_d  # flat floor
    assert mean[0] - mean[floor].mean() > 0.5 * peak_h  # central peak
    # terraced wall: the wall slope has several maxima between the floor and the rim
    wall = (rho > rho_f) & (rho < 1.0)
    slope = np.diff(mean[wall])
    peaks = np.sum((slope[1:-1] > slope[:-2]) & (slope[1:-1] > slope[2:]))
    assert peaks >= 2


def test_depth_continuous_through_the_transition():
    d = np.geomspace(5e3, 60e3, 400)
    depth, rim = morph.fresh_depth_rim(d)
    assert np.abs(np.diff(np.log(depth))).max() < 0.02
    assert np.abs(np.diff(np.log(rim))).max() < 0.02
    w = morph.complex_weight(np.array([15.0e3, 16.0e3, 20.0e3, 21.0e3]))
    assert w[0] == 0 and 0 < w[1] < w[2] < 1 and w[3] == 1  # transition ~15-20 km


def test_mass_balance_of_simple_craters():
    cavity, above = morph.volume_balance()
    assert above / cavity == pytest.approx(1.0, abs=0.2)
    # on a stamped DEM: cavity below the pre-impact surface vs rim + ejecta above it
    p, cat = _single(_world(), 500.0, cells=40, extent=10.0)
    h = A.surface_heights(p)
    assert h[h > 0].sum() / -h[h < 0].sum() == pytest.approx(above / cavity, rel=0.03)


def test_ejecta_thickness_falls_as_mcgetchin():
    _, _, rho, mean = _measure(*_single(_world(), 1000.0, cells=40))
    t = lambda x: np.interp(x, rho, mean)  # noqa: E731
    # rho^-3 (McGetchin et al. 1973) between the rim flank and the taper at 3 R
    assert t(1.6) / t(2.4) == pytest.approx((2.4 / 1.6) ** 3, rel=0.08)


def test_diffusion_is_exact_for_a_gaussian():
    a = 0.3
    for s in (morph.S_MIN, 0.2, 1.0):
        got = morph.diffuse(lambda r: np.exp(-r**2 / (2 * a * a))[None], (0.0, 3.0, morph.EJECTA_END), [s])[0, 0]
        want = a * a / (a * a + s * s) * np.exp(-morph.RHO**2 / (2 * (a * a + s * s)))
        assert np.abs(got - want).max() < 1e-9


def test_degraded_crater_reaches_the_visibility_threshold_at_its_visible_lifetime():
    w = _world(degradation=True)
    for d_m in (20.0, 60.0):  # inside Stopar classes (the lifetime jumps at the class bounds)
        tau = float(w.history.visible_lifetime_gyr(d_m))
        age = float(w.sfd.clock_age_gyr(tau))
        depth, _, _, _ = _measure(*_single(w, d_m, age_gyr=age, cells=50))
        assert depth / d_m == pytest.approx(w.config.craters.visible_depth_to_diameter, rel=0.05)
        younger, _, _, _ = _measure(*_single(w, d_m, age_gyr=float(w.sfd.clock_age_gyr(0.3 * tau)), cells=50))
        assert younger / d_m > 0.065  # still clearly a crater at a third of its lifetime


def test_overprinting_references_the_surface_as_it_is():
    # H1 (old, 400 m) is partly erased by H2 (younger, 200 m) whose centre lies on H1's wall;
    # G (20 m, youngest) forms inside H2. G must be excavated from the surface H2 left (its
    # reference level = that surface at its centre), not from H1's erased bowl, or its floor
    # steps against its surroundings (a false pit).
    w = _world()
    R = w.radius_m
    x2, xg = 110.0, 118.0
    lat = [0.0, 0.0, 0.0]
    lon = [0.0, x2 / R, xg / R]
    pop = w.make_population(lat, lon, [400.0, 200.0, 20.0], [3.0, 1.0, 0.1])
    cs = w.resolve(pop)
    hosts = w.make_population(lat[:2], lon[:2], [400.0, 200.0], [3.0, 1.0])
    p = w.patch((0.0, xg / R), 40.0, 0.25, population=hosts)
    surface = float(A.surface_heights(p)[80, 80])  # the layer at G's centre before G
    assert abs(cs.cref[2] - surface) < 0.005 * 20.0
    # the old model's reference (the sum of both hosts' profiles at G, ignoring that H2 erased
    # H1 there) differs from the surface by more than 0.02 D: this test would catch it
    naive = 0.0
    for k, xc in ((0, 0.0), (1, x2)):
        rows = cs.morph.rows(cs.s_true[[k]], np.array([k]))[0]
        naive += np.interp(abs(xg - xc) / (cs.pop.d[k] / 2), morph.RHO, rows)
    assert abs(naive - surface) > 0.02 * 20.0
