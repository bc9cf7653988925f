"""DEM measurements against analytic surfaces: craters, curvature, roughness, SFD statistics."""

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.frames import MOON, Body, SiteFrame, pf_to_latlon
from lunarsim.terrain import CraterCatalog, HeightPatch
from lunarsim.terrain import analysis as an

EJECTA_END = 2.5


def _crater_heights(dx, dy, a, b, theta, depth, rim, base):
    """Paraboloid bowl with its crest at rho = 1 and an r^-3 flank to 2.5 R (above ``base``)."""
    u = dx * np.cos(theta) + dy * np.sin(theta)
    v = -dx * np.sin(theta) + dy * np.cos(theta)
    rho = np.hypot(u / a, v / b)
    flank = rim * (np.maximum(rho, 1.0) ** -3 - EJECTA_END**-3) / (1 - EJECTA_END**-3)
    h = np.where(rho <= 1.0, rim - depth * (1.0 - rho**2), np.where(rho < EJECTA_END, flank, 0.0))
    return base + h


def _site(radius_m=MOON.radius_m):
    body = Body("test", radius_m, MOON.gm_m3_s2, MOON.j2, MOON.surface_gravity_m_s2)
    return SiteFrame.at_latlon(0.3, -0.7, body=body)


def _grid(extent_m, res):
    n = int(round(extent_m / res)) + 1
    return (np.arange(n) - (n - 1) / 2) * res


def _patch_of(h_above_sphere, x, y, site):
    """A HeightPatch holding heights along the site up axis (curvature drop included)."""
    R = float(np.linalg.norm(site.origin_pf))
    r2 = x[None, :] ** 2 + y[:, None] ** 2
    z = np.sqrt((R + h_above_sphere) ** 2 - r2) - R
    return HeightPatch(heights=z.astype(np.float32), x_m=x, y_m=y, resolution_m=float(x[1] - x[0]),
                       site=site, crater_ids=np.zeros(0, np.int64))


def _catalog(site, cx, cy, rim_plane_h, a, b, theta_site):
    """One-crater catalog: centre on the rim plane, major axis given in the site frame."""
    R = float(np.linalg.norm(site.origin_pf))
    z = np.sqrt((R + rim_plane_h) ** 2 - cx**2 - cy**2) - R
    c_pf = site.to_pf(np.array([[cx, cy, z]]))
    lat, lon, _ = pf_to_latlon(c_pf, radius_m=R)
    major_pf = site.vector_to_pf(np.array([[np.cos(theta_site), np.sin(theta_site), 0.0]]))[0]
    east = np.array([-np.sin(lon[0]), np.cos(lon[0]), 0.0])
    north = np.array([-np.sin(lat[0]) * np.cos(lon[0]), -np.sin(lat[0]) * np.sin(lon[0]), np.cos(lat[0])])
    angle = np.arctan2(major_pf @ north, major_pf @ east)
    one = np.ones(1)
    return CraterCatalog(id=np.array([7]), lat_rad=lat, lon_rad=lon, center_pf=c_pf, diameter_m=2 * np.sqrt(a * b) * one,
                         depth_m=one, rim_height_m=one, age_gyr=one, degradation=one, a_m=a * one, b_m=b * one,
                         angle_rad=np.atleast_1d(angle))


def _crater_patch(*, a, b, theta, depth, rim, base=0.0, cx=0.0, cy=0.0, extent=400.0, res=0.5,
                  radius_m=MOON.radius_m):
    site = _site(radius_m)
    x = _grid(extent, res)
    h = _crater_heights(x[None, :] - cx, x[:, None] - cy, a, b, theta, depth, rim, base)
    return _patch_of(h, x, x, site), _catalog(site, cx, cy, base + rim, a, b, theta)


def test_circular_paraboloid_crater_recovers_pike_quantities():
    D = 100.0
    patch, cat = _crater_patch(a=D / 2, b=D / 2, theta=0.0, depth=0.2 * D, rim=0.05 * D, base=3.0)
    m = an.measure_craters(patch, cat)
    assert m.valid[0] and m.inside[0] and m.cells_across[0] == pytest.approx(200.0)
    assert m.depth_m[0] == pytest.approx(20.0, rel=0.03)
    assert m.rim_height_m[0] == pytest.approx(5.0, rel=0.05)
    assert m.depth_to_diameter[0] == pytest.approx(0.2, rel=0.03)
    assert m.crest_diameter_m[0] == pytest.approx(D, rel=0.03)
    assert m.floor_m[0] == pytest.approx(3.0 + 5.0 - 20.0, abs=0.02)
    assert m.surroundings_m[0] == pytest.approx(3.0, abs=0.02)
    assert m.crest_height_m[0] == pytest.approx(8.0, abs=0.25)


def test_crest_rho_is_quantised_by_the_step():
    """Crest at rho = 1.025, between two samples at the default step; a finer step finds it."""
    D = 100.0
    site = _site()
    x = _grid(400.0, 0.5)
    h = _crater_heights(x[None, :], x[:, None], 0.5 * D * 1.025, 0.5 * D * 1.025, 0.0, 20.0, 5.0, 0.0)
    patch, cat = _patch_of(h, x, x, site), _catalog(site, 0.0, 0.0, 5.0, D / 2, D / 2, 0.0)
    assert abs(an.measure_craters(patch, cat).crest_rho[0] - 1.025) == pytest.approx(0.025, abs=1e-9)
    assert an.measure_craters(patch, cat, rho_step=0.005).crest_diameter_m[0] == pytest.approx(1.025 * D, rel=0.005)


def test_elliptical_crater_at_an_angle():
    a, b, theta = 60.0, 45.0, np.radians(35.0)
    patch, cat = _crater_patch(a=a, b=b, theta=theta, depth=0.18 * 2 * np.sqrt(a * b), rim=4.0)
    m = an.measure_craters(patch, cat)
    assert m.theta_rad[0] == pytest.approx(theta, abs=1e-6)
    assert m.depth_to_diameter[0] == pytest.approx(0.18, rel=0.03)
    assert m.crest_diameter_m[0] == pytest.approx(2 * np.sqrt(a * b), rel=0.03)
    rho, prof = an.radial_profile(patch, cat, 0)
    assert prof.shape == (16, rho.size) and rho[-1] == pytest.approx(3.0)
    crest = rho[np.argmax(np.where((rho >= 0.6) & (rho <= 1.6), prof, -np.inf), axis=1)]
    assert np.all(np.abs(crest - 1.0) <= 0.05)  # every azimuth finds the rim at rho = 1
    # the same crater catalogued with its axes swapped: the profiles cross the rim elsewhere
    wrong = CraterCatalog(**{**{k: getattr(cat, k) for k in cat.__dataclass_fields__},
                             "angle_rad": cat.angle_rad + np.pi / 2})
    rho, prof = an.radial_profile(patch, wrong, 0)
    crest = rho[np.argmax(np.where((rho >= 0.6) & (rho <= 1.6), prof, -np.inf), axis=1)]
    assert np.ptp(crest) > 0.3


def test_crater_on_a_curved_patch():
    """Small sphere (R = 30 km), crater 320 m off-centre: the drop there is 1.7 m, the tilt 0.6 deg."""
    R = 30e3
    patch, cat = _crater_patch(a=50.0, b=50.0, theta=0.0, depth=20.0, rim=5.0, base=3.0, cx=250.0, cy=-200.0,
                               extent=800.0, res=0.5, radius_m=R)
    drop = (250.0**2 + 200.0**2) / (2 * R)
    m = an.measure_craters(patch, cat)
    assert m.x_m[0] == pytest.approx(250.0, abs=1e-6) and m.y_m[0] == pytest.approx(-200.0, abs=1e-6)
    assert m.surroundings_m[0] == pytest.approx(3.0, abs=0.02)  # not 3 - drop
    assert drop > 1.5
    assert m.depth_m[0] == pytest.approx(20.0, rel=0.03)
    assert m.rim_height_m[0] == pytest.approx(5.0, rel=0.05)
    assert m.valid[0]


def test_remove_curvature_inverts_the_site_heights():
    x = _grid(20e3, 100.0)
    h = np.random.default_rng(3).normal(0.0, 50.0, (x.size, x.size))
    patch = _patch_of(h, x, x, _site())
    assert np.allclose(an.surface_heights(patch), h, atol=1e-4)  # float32 z of up to -29 m
    assert np.allclose(an.remove_curvature(np.sqrt((MOON.radius_m + h) ** 2 - x[None, :] ** 2 - x[:, None] ** 2)
                                           - MOON.radius_m, x, x, MOON.radius_m), h, atol=1e-6)


def test_invalid_when_outside_or_unresolved():
    patch, cat = _crater_patch(a=50.0, b=50.0, theta=0.0, depth=20.0, rim=5.0, cx=100.0, extent=400.0, res=1.0)
    assert not an.measure_craters(patch, cat).valid[0]  # rho = 3 reaches x = 250 > 200
    patch, cat = _crater_patch(a=1.0, b=1.0, theta=0.0, depth=0.4, rim=0.1, extent=40.0, res=1.0)
    m = an.measure_craters(patch, cat)
    assert m.inside[0] and not m.valid[0] and np.isnan(m.depth_m[0])  # 2 cells across
    assert len(an.measure_craters(patch, CraterCatalog.empty())) == 0
    with pytest.raises(InputError, match="rho_max"):
        an.measure_craters(patch, cat, rho_max=2.0)


def _fbm(n, hurst, rng):
    """Periodic fBm by spectral synthesis: PSD ~ k^-(2H + 2)."""
    k = np.hypot(*np.meshgrid(np.fft.fftfreq(n), np.fft.fftfreq(n)))
    amp = np.zeros_like(k)
    amp[k > 0] = k[k > 0] ** -(hurst + 1.0)
    return np.real(np.fft.ifft2(np.fft.fft2(rng.normal(size=(n, n))) * amp))


def test_deviogram_of_fbm_recovers_hurst():
    z = _fbm(512, 0.7, np.random.default_rng(1))
    lags = np.array([2, 4, 8, 16, 32])
    nu = an.deviogram(z, 2.0, lags)
    H, nu0 = an.hurst_fit(lags * 2.0, nu, reference_m=16.0)
    assert H == pytest.approx(0.7, abs=0.05)
    assert nu0 == pytest.approx(nu[2], rel=0.05)
    # a regional tilt adds an H = 1 component; detrending removes it
    tilted = z + 0.1 * np.std(z) * np.arange(512)[None, :]
    assert an.hurst_fit(lags, an.deviogram(tilted, 2.0, lags))[0] > 0.8
    assert an.hurst_fit(lags, an.deviogram(tilted, 2.0, lags, detrend=True))[0] == pytest.approx(0.7, abs=0.05)


def test_deviogram_pools_rows_and_columns():
    z = np.zeros((4, 6))
    z[:, ::2] = 1.0  # rows alternate 1, 0 (lag 1 difference 1); columns constant
    nrow, ncol = 4 * 5, 3 * 6
    assert an.deviogram(z, 1.0, [1])[0] == pytest.approx(np.sqrt(nrow / (nrow + ncol)))
    with pytest.raises(InputError, match="lags_cells"):
        an.deviogram(z, 1.0, [0])


def test_slopes_of_tilted_planes():
    x = _grid(400.0, 2.0)
    tilt = np.radians(5.0)
    z = np.tan(tilt) * x[None, :] + 0.0 * x[:, None]
    s = an.slopes(z, 2.0, 17.0)
    k = an.baseline_cells(2.0, 17.0)
    assert k == 8 and an.baseline_cells(1.0, 17.0) == 17
    n_row = x.size * (x.size - k)
    assert s.size == n_row + (x.size - k) * x.size
    assert np.allclose(s[:n_row], tilt) and np.allclose(s[n_row:], 0.0)
    z2 = np.tan(0.03) * x[None, :] - np.tan(0.05) * x[:, None]
    s2 = an.slopes(z2, 2.0, 17.0)
    assert np.allclose(s2[:n_row], 0.03) and np.allclose(s2[n_row:], 0.05)
    assert np.allclose(an.slopes(z2, 2.0, 17.0, detrend=True), 0.0, atol=1e-9)
    assert an.median_slope_deg(z2, 2.0, 17.0) == pytest.approx(np.degrees(0.04))  # half 0.03, half 0.05


def test_curvature_does_not_bias_slopes():
    """A smooth sphere (R = 30 km) seen from its site frame: zero slope once the drop is removed."""
    x = _grid(2000.0, 4.0)
    patch = _patch_of(np.zeros((x.size, x.size)), x, x, _site(30e3))
    raw = an.slopes(patch.heights, 4.0, 16.0)
    assert np.degrees(np.max(raw)) > 1.0  # r / R = 1000 / 30e3 rad at the edge
    assert np.max(an.slopes(an.surface_heights(patch), 4.0, 16.0)) < 1e-6


def _power_law_sample(c, k_exp, d_min, d_max, area, rng):
    lam = c * area * (d_min**k_exp - d_max**k_exp)
    u = rng.random(rng.poisson(lam))
    return (d_min**k_exp - u * (d_min**k_exp - d_max**k_exp)) ** (1.0 / k_exp)


def test_r_plot_of_d_minus_2_power_law_is_flat():
    c, area = 0.1, 1e8
    d_min, d_max = 1000.0 * 2.0**-6, 1000.0  # standard sqrt(2) bin edges
    d = _power_law_sample(c, -2.0, d_min, d_max, area, np.random.default_rng(5))
    dbar, r, err = an.r_plot(d, area)
    assert dbar.size == 12 and np.allclose(dbar[0], d_min * 2**0.25)
    r0 = c * 2**0.75 * 0.5 / (np.sqrt(2) - 1)  # R of N = C D^-2 in sqrt(2) bins
    assert np.allclose(an.r_of_cumulative(lambda x: c * x**-2.0, dbar), r0)
    chi2 = np.sum(((r - r0) / err) ** 2)
    assert chi2 < 32.9  # chi2(12) 99.9 %
    slope = np.polyfit(np.log(dbar), np.log(r), 1, w=r / err)[0]
    assert abs(slope) < 0.05
    # the same with per-crater count areas
    assert np.allclose(an.r_plot(d, np.full(d.size, area))[1], r)


def test_cumulative_sfd_recovers_c():
    c, area = 0.1, 1e8
    d_min, d_max = 20.0, 2000.0
    d = _power_law_sample(c, -2.0, d_min, d_max, area, np.random.default_rng(6))
    ds, n = an.cumulative_sfd(d, area)
    assert np.all(np.diff(ds) <= 0) and n[-1] == pytest.approx(d.size / area)
    for d0 in (20.0, 50.0, 200.0):
        i = np.searchsorted(-ds, -d0, side="right") - 1
        count = n[i] * area
        c_hat = count / area / (ds[i] ** -2 - d_max**-2)
        assert c_hat == pytest.approx(c, abs=3 * c / np.sqrt(count))
    ds, n = an.cumulative_sfd([5.0, 3.0, 5.0, 1.0], [1.0, 2.0, 4.0, 1.0])
    assert ds.tolist() == [5.0, 5.0, 3.0, 1.0] and n.tolist() == [1.25, 1.25, 1.75, 2.75]
    with pytest.raises(InputError, match="diameters_m"):
        an.cumulative_sfd([1.0, -2.0], 1.0)


def test_count_in_patch_uses_crater_centres():
    site = _site()
    x = _grid(100.0, 1.0)
    patch = _patch_of(np.zeros((x.size, x.size)), x, x, site)
    cats = [_catalog(site, cx, cy, 0.0, 5.0, 5.0, 0.0) for cx, cy in ((0, 0), (49.9, -49.9), (51, 0), (0, -60))]
    assert an.count_in_patch(patch, CraterCatalog.concatenate(cats)).tolist() == [True, True, False, False]


def test_hillshade_faces_the_sun():
    x = _grid(100.0, 1.0)
    slope_east_down = -0.3 * x[None, :] + 0.0 * x[:, None]  # surface faces east
    east = an.hillshade(slope_east_down, 1.0, sun_azimuth_deg=90.0, sun_elevation_deg=20.0)
    west = an.hillshade(slope_east_down, 1.0, sun_azimuth_deg=270.0, sun_elevation_deg=20.0)
    assert np.all(east > west)
    n = np.array([0.3, 0.0, 1.0]) / np.hypot(0.3, 1.0)
    s = np.array([np.cos(np.radians(20)), 0.0, np.sin(np.radians(20))])
    assert np.allclose(east, n @ s)
