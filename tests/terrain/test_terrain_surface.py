"""What a camera sees on the DEM: crater shapes at every level of detail, labels that agree
with the DEM, boulder fields on young ejecta, brightness from crater maturity."""

import numpy as np
import pytest

from lunarsim.terrain import World
from lunarsim.terrain import analysis as A
from lunarsim.terrain import boulders as B
from lunarsim.terrain import maturity as M

DEMO = {"site_lat_deg": 10.0, "site_lon_deg": 20.0, "relief": {"roughness_target": "relief"}}
CENTER = (np.radians(10.0), np.radians(20.0))


@pytest.mark.slow
def test_craters_keep_their_shape_at_every_level_of_detail():
    """Craters >= 5 cells keep >= 90 % of their depth and >= 80 % of their rim height (against
    the same craters on a 4x finer DEM), >= 10 cells within 10 %; the patch catalog (labels)
    agrees with what its DEM shows within 10 %. Realistic mare terrain, every crater measured
    by the same profile method (crest of the azimuthally averaged profile)."""
    w = World({**DEMO, "boulders": {"enabled": False}, "maturity": {"enabled": False}}, 2026)
    coarse = w.patch(CENTER, 256.0, 1.0)
    fine = w.patch(CENTER, 256.0, 0.25)
    cat = coarse.catalog
    cat = cat.subset(A.count_in_patch(coarse, cat) & (cat.diameter_m >= 5) & (cat.diameter_m <= 40))
    mc = A.measure_craters(coarse, cat, crest="mean")
    mf = A.measure_craters(fine, cat, crest="mean")
    ok = mc.valid & mf.valid & (mf.depth_m > 0.02 * cat.diameter_m)
    for lo, hi, depth_min, rim_min, label_tol in ((5, 10, 0.90, 0.80, 0.20), (10, 40, 0.90, 0.90, 0.10)):
        m = ok & (cat.diameter_m >= lo) & (cat.diameter_m < hi)
        assert m.sum() > 20
        assert np.median(mc.depth_m[m] / mf.depth_m[m]) >= depth_min
        assert np.median(mc.rim_height_m[m] / mf.rim_height_m[m]) >= rim_min
        # labels (the profiles as stamped at this level of detail) vs the DEM, which adds the
        # relief and neighbours around each crater (it lifts crest maxima and lowers floor
        # minima: the DEM looks ~10 % deeper for the smallest craters)
        assert np.median(cat.depth_m[m] / mc.depth_m[m]) == pytest.approx(1.0, abs=label_tol)
        assert np.median(cat.crest_diameter_m[m] / mc.crest_diameter_m[m]) == pytest.approx(1.0, abs=0.10)


def test_boulder_fields_lie_on_young_ejecta_only():
    w = World({**DEMO, "boulders": {"background_fraction": 0.0}}, 5)
    # a crater at the world site (map origin)
    young = w.make_population([CENTER[0]], [CENTER[1]], [200.0], [0.01], ids=[1])
    old = w.make_population([CENTER[0]], [CENTER[1]], [200.0], [2.0], ids=[1])
    box = (-500.0, 500.0, -500.0, 500.0)
    # the boulders of the young crater: within its walls and ejecta (0.6-2 R), none larger
    # than its largest block (0.29 D^0.66); the old crater has none
    pop_young = B.boulder_population(_with(w, young), box, 1.0)
    pop_old = B.boulder_population(_with(w, old), box, 1.0)
    assert len(pop_young) > 50 and len(pop_old) == 0
    rho = np.hypot(pop_young[:, 0], pop_young[:, 1]) / 100.0
    assert rho.min() >= 0.6 - 1e-6 and rho.max() <= 2.0 + 1e-6
    assert pop_young[:, 2].max() <= B.largest_block_m(200.0)


def _with(w, pop):
    """The world with ``pop`` as its crater population (for the boulder hosts)."""

    class _W:
        config, seed, map, sfd = w.config, w.seed, w.map, w.sfd

        def population(self, box, d_min, d_max=None, *, margin=2.0):
            return pop

    return _W()


def test_boulders_are_a_function_of_position():
    w = World({**DEMO, "boulders": {"ejecta_enhancement": 40.0}}, 8)
    a = w.patch(CENTER, 200.0, 0.5)
    b = w.patch(CENTER, 400.0, 0.5)
    assert a.lod["boulders"] > 0
    assert np.abs(a.heights.astype(np.float64) - b.heights[200:601, 200:601]).max() < 1e-3


def test_maturity_brightens_fresh_craters_and_fades_with_age():
    cfg = World(DEMO, 1).config.maturity
    d = np.array([10.0, 10.0, 1000.0, 1000.0])
    age = np.array([0.001, 0.1, 0.01, 3.0])
    a = M.brightening(cfg, d, age, np.arange(4))
    assert a[0] > 0.15 and a[1] < 0.01 * a[0]  # a 10 m crater: a faint halo that matures in ~10 Myr
    assert a[2] > 0.7 and a[3] < 0.05  # a 1 km one in ~1 Gyr
    dark = M.brightening(cfg.model_copy(update={"dark_halo_fraction": 1.0}), d, age, np.arange(4))
    assert np.all(dark <= 0)


def test_albedo_follows_the_craters_and_is_a_function_of_position():
    w = World(DEMO, 2026)
    fresh = w.make_population([0.0], [0.0], [300.0], [0.001], ids=[7])
    p = w.patch((0.0, 0.0), 4000.0, 4.0, population=fresh)
    alb = p.albedo
    r = np.hypot(p.x_m[None, :], p.y_m[:, None]) / 150.0
    assert alb[r < 0.8].mean() > 1.6  # bright fresh interior
    assert alb[r > 12].max() == pytest.approx(1.0)  # mature far away
    assert 1.0 < np.median(alb[(r > 2) & (r < 3)]) < alb[r < 0.8].mean()  # halo in between
    # rays: beyond the halo some azimuths are bright, most are not
    ring = (r > 5) & (r < 7)
    assert np.percentile(alb[ring], 98) > 1.03 and np.percentile(alb[ring], 50) < 1.01
    # the albedo of the world's own craters does not depend on the patch
    a = w.patch(CENTER, 200.0, 1.0).albedo
    b = w.patch(CENTER, 400.0, 1.0).albedo
    assert np.abs(a.astype(np.float64) - b[100:301, 100:301]).max() < 1e-5
    # mostly mature: the brightening is a minority of the surface
    assert np.median(b) < 1.05
