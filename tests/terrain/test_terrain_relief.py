"""The terrain as a function of position, its relief statistics and the LOLA roughness."""

import numpy as np
import pytest

from lunarsim.frames import pf_to_latlon
from lunarsim.terrain import World
from lunarsim.terrain import analysis as A
from lunarsim.terrain.config import MEDIAN_ABS_GAUSSIAN, ReliefConfig

FAST = {"relief": {"roughness_target": "relief"}, "maturity": {"enabled": False}}
CENTER = (0.01, -0.02)


@pytest.fixture(scope="module")
def world():
    return World({**FAST, "boulders": {"enabled": False}}, 11)


def _relief_patch(preset, seed, n=1025, res=1.0):
    w = World({"relief": {"preset": preset, "roughness_target": "relief"}, "craters": {"enabled": False},
               "boulders": {"enabled": False}}, seed)
    return A.surface_heights(w.patch((0.1 * seed, 0.2), (n - 1) * res, res))


def _nu(h, lag):
    dx = h[:, lag:] - h[:, :-lag]
    dy = h[lag:] - h[:-lag]
    return np.sqrt(0.5 * (np.mean(dx**2) + np.mean(dy**2))), np.median(np.abs(np.concatenate([dx.ravel(), dy.ravel()])))


@pytest.mark.parametrize("preset,hurst,median_deg", [("mare", 0.76, 2.0), ("highlands", 0.95, 7.5)])
def test_relief_alone_has_the_preset_deviogram(preset, hurst, median_deg):
    lags = np.array([4, 8, 16, 32, 64])
    nus, med17 = [], []
    for seed in (1, 2, 3):
        h = _relief_patch(preset, seed)
        nus.append([_nu(h, lag)[0] for lag in lags])
        med17.append(_nu(h, 17)[1])
    nu = np.sqrt(np.mean(np.square(nus), axis=0))
    assert np.polyfit(np.log(lags), np.log(nu), 1)[0] == pytest.approx(hurst, abs=0.05)
    nu17 = np.exp(np.interp(np.log(17.0), np.log(lags), np.log(nu)))
    rms = ReliefConfig(preset=preset).rms_slope
    assert nu17 / 17.0 == pytest.approx(rms, rel=0.10)
    assert rms == pytest.approx(np.tan(np.radians(median_deg)) / MEDIAN_ABS_GAUSSIAN)
    assert np.degrees(np.arctan(np.mean(med17) / 17.0)) == pytest.approx(median_deg, rel=0.10)


def test_relief_continues_down_to_the_cell_size():
    # a 0.25 m grid holds the relief's cell averages down to its own scale: the deviogram at
    # 1 and 2 cells is the preset's power law times the cell-average transfer (0.9 at the cell)
    w = World({"relief": {"roughness_target": "relief"}, "craters": {"enabled": False},
               "boulders": {"enabled": False}}, 3)
    res = 0.25
    h = A.surface_heights(w.patch((0.05, 0.1), 128.0, res))
    got = A.deviogram(h, res, np.array([1, 2, 4]))
    want = w.relief.deviogram(np.array([1, 2, 4]) * res, res)
    assert np.allclose(got, want, rtol=0.15)
    power_law = w.relief.deviogram(np.array([64.0]))[0] * (np.array([1, 2, 4]) * res / 64.0) ** w.relief.hurst
    assert np.all(got > 0.7 * power_law)  # not truncated below 4 cells any more


def _node_points(p, ii, jj, R):
    z = np.sqrt(R**2 - p.x_m[jj] ** 2 - p.y_m[ii] ** 2) - R
    pts = p.site.to_pf(np.stack([p.x_m[jj], p.y_m[ii], z], -1))
    lat, lon, _ = pf_to_latlon(pts, radius_m=R)
    return lat, lon


def _radial(p, ii, jj, R):
    z = p.heights[ii, jj].astype(np.float64)
    return np.sqrt(p.x_m[jj] ** 2 + p.y_m[ii] ** 2 + (R + z) ** 2) - R


def test_the_same_point_gets_the_same_height_from_any_patch_and_height_at(world):
    R = world.radius_m
    a = world.patch(CENTER, 256.0, 1.0)
    b = world.patch(CENTER, 512.0, 1.0)  # same nodes, larger patch
    assert np.abs(a.heights.astype(np.float64) - b.heights[128:385, 128:385]).max() < 1e-3
    rng = np.random.default_rng(0)
    ii, jj = rng.integers(0, 257, 300), rng.integers(0, 257, 300)
    lat, lon = _node_points(a, ii, jj, R)
    assert np.abs(_radial(a, ii, jj, R) - world.height_at(lat, lon, 1.0)).max() < 1e-3
    # a patch centred elsewhere (another site frame) through the same planet-fixed points
    c = world.patch((CENTER[0] + 60.0 / R, CENTER[1] + 40.0 / R), 256.0, 1.0)
    kk, ll = rng.integers(0, 257, 300), rng.integers(0, 257, 300)
    lat2, lon2 = _node_points(c, kk, ll, R)
    assert np.abs(_radial(c, kk, ll, R) - world.height_at(lat2, lon2, 1.0)).max() < 1e-3


def test_height_sampler_gives_height_at_with_the_craters_resolved_once(world):
    # the altimeter's ray march queries the same ground dozens of times; the sampler resolves
    # the region's craters once and must not change a height (inside and outside its region)
    R = world.radius_m
    rng = np.random.default_rng(3)
    lat = CENTER[0] + rng.uniform(-1, 1, 400) * 300.0 / R
    lon = CENTER[1] + rng.uniform(-1, 1, 400) * 300.0 / R
    f = world.height_sampler(lat[:50], lon[:50], 2.0, margin_m=100.0)
    for la, lo in ((lat, lon), (lat + 2000.0 / R, lon)):  # mostly inside; all outside
        np.testing.assert_allclose(f(la, lo), world.height_at(la, lo, 2.0), rtol=0, atol=1e-6)
    assert f(lat[:6].reshape(2, 3), lon[:6].reshape(2, 3)).shape == (2, 3)


def test_adjacent_tiles_have_no_seams(world):
    R = world.radius_m
    west = world.patch(CENTER, 200.0, 1.0)
    east = world.patch((CENTER[0], CENTER[1] + 200.0 / (R * np.cos(CENTER[0]))), 200.0, 1.0)
    # the east tile's western edge column is on the west tile's eastern edge (through height_at)
    ii = np.arange(0, 201, 5)
    lat, lon = _node_points(east, ii, np.zeros_like(ii), R)
    assert np.abs(_radial(east, ii, np.zeros_like(ii), R) - world.height_at(lat, lon, 1.0)).max() < 1e-3
    lat, lon = _node_points(west, ii, np.full_like(ii, 200), R)
    assert np.abs(_radial(west, ii, np.full_like(ii, 200), R) - world.height_at(lat, lon, 1.0)).max() < 1e-3


def test_resolutions_agree_after_area_averaging(world):
    fine = A.surface_heights(world.patch(CENTER, 512.0, 1.0))
    coarse = A.surface_heights(world.patch(CENTER, 512.0, 4.0))
    # area average of the fine grid over each coarse cell (nodes of the coarse grid are every
    # 4th fine node: the cell holds fine nodes -2..+2 with trapezoid end weights)
    w1 = np.array([0.5, 1, 1, 1, 0.5]) / 4.0
    k = np.outer(w1, w1)
    from scipy.ndimage import correlate

    avg = correlate(fine, k, mode="nearest")[::4, ::4]
    d = (avg - coarse)[2:-2, 2:-2]
    nu_cell = A.deviogram(coarse, 4.0, np.array([1]))[0]
    assert np.sqrt(np.mean(d**2)) < 0.35 * nu_cell
    assert abs(d.mean()) < 0.05 * nu_cell
    # point-sampling the fine grid instead would disagree more: averaging is what agrees
    assert np.sqrt(np.mean(d**2)) < np.sqrt(np.mean((fine[::4, ::4] - coarse)[2:-2, 2:-2] ** 2))


@pytest.mark.slow
@pytest.mark.parametrize("preset,age", [("mare", 3.5), ("highlands", 3.9)])
def test_whole_terrain_matches_the_lola_roughness(preset, age):
    """Relief + craters + boulders: median slope at 17 m and Hurst exponent (17-272 m) within
    10 % of Rosenburg et al. (2011) for the preset, averaged over three 4 km patches away from
    the calibration sites."""
    w = World({"relief": {"preset": preset}, "craters": {"surface_age_gyr": age}, "maturity": {"enabled": False},
               "site_lat_deg": 10.0, "site_lon_deg": 20.0}, 2026)
    cfg = w.config.relief
    res = cfg.baseline_m / 4
    lags = np.array([4, 8, 16, 32, 64])
    meds, nus = [], []
    for dlat, dlon in ((0.6, 0.3), (-0.6, 0.2), (0.1, -0.7)):
        p = w.patch((np.radians(10.0 + dlat), np.radians(20.0 + dlon)), 4096.0, res)
        h = A.surface_heights(p)
        meds.append(A.median_slope_deg(h, res, cfg.baseline_m, detrend=True))
        nus.append(A.deviogram(h, res, lags, detrend=True))
    nu = np.sqrt(np.mean(np.square(nus), axis=0))
    hurst = np.polyfit(np.log(lags * res), np.log(nu), 1)[0]
    assert np.mean(meds) == pytest.approx(np.degrees(cfg.median_slope_rad), rel=0.10)
    assert hurst == pytest.approx(cfg.hurst_value, rel=0.10)
    # the craters carry most of the mare's roughness at the baseline; the relief completes it
    assert w.roughness["crater_median_slope_deg"] > (0.6 if preset == "mare" else 0.1) * np.degrees(cfg.median_slope_rad)
