"""Crater populations: production, equilibrium, ages and degradation agree with each other."""

import numpy as np
import pytest

from lunarsim.errors import ConfigError
from lunarsim.terrain import World
from lunarsim.terrain.config import CraterConfig
from lunarsim.terrain.degradation import CraterHistory, diffusivity_comparison
from lunarsim.terrain.sfd import CraterSFD, chronology_n1, equilibrium, neukum_production_1gyr

NO_RELIEF = {"relief": {"enabled": False}, "boulders": {"enabled": False}, "maturity": {"enabled": False}}


def _world(craters, seed=7):
    return World({**NO_RELIEF, "craters": craters}, seed)


def _mle_slope(d, dmin):
    """Maximum-likelihood cumulative slope K of N(>=D) ~ D^K (untruncated Pareto)."""
    return -d.size / np.sum(np.log(d / dmin))


def test_neukum_reference_values():
    # a0 = -3.0876: N(>=1 km, 1 Gyr) = 10^a0 per km^2
    assert neukum_production_1gyr(1000.0) * 1e6 == pytest.approx(10**-3.0876, rel=1e-9)
    assert chronology_n1(1.0) == pytest.approx(5.44e-14 * (np.exp(6.93) - 1) + 8.38e-4)
    assert equilibrium(1.0) == pytest.approx(10**-1.1)
    # REFERENCE: on a 3.5 Gyr mare craters below ~200 m are equilibrium-limited
    s = CraterSFD(CraterConfig(surface_age_gyr=3.5))
    assert s.production(100.0) > equilibrium(100.0)
    assert s.production(1000.0) < equilibrium(1000.0)


def test_rate_time_counts_the_early_bombardment():
    s = CraterSFD(CraterConfig(surface_age_gyr=3.9))
    # N1(3.9 Gyr) / N1'(0): the 3.9 Gyr highlands saw ~39 Gyr of present-day cratering
    assert s.surface_rate_age_gyr == pytest.approx(chronology_n1(3.9) / (5.44e-14 * 6.93 + 8.38e-4))
    assert 35 < s.surface_rate_age_gyr < 45
    t = np.array([0.0, 0.5, 2.0, 3.5, 3.9])
    assert np.allclose(s.clock_age_gyr(s.rate_age_gyr(t)), t, atol=1e-4)
    p = CraterSFD(CraterConfig(sfd="power_law"))
    assert p.rate_age_gyr(2.0) == 2.0  # constant rate


def _visible_count(w, d_lo, radius_m):
    cat = w.catalog((0.0, 0.0), radius_m, min_diameter_m=d_lo)
    return int(np.sum(cat.diameter_m >= d_lo)), np.pi * radius_m**2


# region radius per diameter so that each bin has ~100-400 craters
_BINS = ((10.0, 250.0), (30.0, 700.0), (100.0, 2500.0), (300.0, 9000.0), (1000.0, 40000.0), (5000.0, 250000.0))


@pytest.mark.parametrize("age", [0.1, 1.0, 3.5, 3.9])
def test_visible_density_follows_min_production_equilibrium(age):
    """The recognisable craters (d/D >= 0.05) of a surface follow min(Neukum production,
    Trask equilibrium) within a factor 1.5 from 10 m to 5 km (the issue's acceptance band)."""
    w = _world({"surface_age_gyr": age, "d_min_m": 2.0}, seed=3)
    for d_lo, radius in _BINS:
        n, area = _visible_count(w, d_lo, radius)
        want = float(np.minimum(w.sfd.production(d_lo), equilibrium(d_lo)) - w.sfd.production(1e5)) * area
        slack = 3 * np.sqrt(max(want, 1.0))
        assert want / 1.5 - slack < n < 1.5 * want + slack, (age, d_lo, n, want)


def test_ghost_craters_stay_as_subtle_relief_and_are_not_counted():
    w = _world({"surface_age_gyr": 3.5, "d_min_m": 2.0}, seed=4)
    every = w.catalog((0.0, 0.0), 400.0, min_diameter_m=10.0, visible_only=False)
    vis = w.catalog((0.0, 0.0), 400.0, min_diameter_m=10.0)
    ghosts = every.subset(~every.visible)
    assert set(vis.id) <= set(every.id) and np.all(vis.visible)
    # in the equilibrium range about 1.8 ghosts per recognisable crater (d/D 0.05 -> 0.02)
    assert 1.4 < len(ghosts) / len(vis) < 2.4
    dd = ghosts.depth_m / ghosts.diameter_m
    assert np.percentile(dd, 90) < 0.05 and np.percentile(dd, 5) > 0.015
    assert np.all(vis.depth_m / vis.diameter_m >= 0.05 - 1e-9)


def test_equilibrium_diffusivity_against_measured_values():
    cfg = CraterConfig()
    h = CraterHistory(cfg, CraterSFD(cfg))
    # the k that makes degradation and the equilibrium agree is within a factor 4 of C. Fassett's
    # measured small-crater diffusivities (10-100 m: 1.3-3.8x, between them and Fassett &
    # Thomson's 5.5 (D / 1 km)^0.9)
    r = diffusivity_comparison(h, np.array([10.0, 20.0, 50.0, 100.0]))
    assert np.all((r > 0.5) & (r < 4.0)), r
    # measured diffusivities on request: then the visible lifetime follows from them
    f = CraterConfig(diffusivity="fassett")
    hf = CraterHistory(f, CraterSFD(f))
    assert hf.diffusivity_m2_myr(20.0) == pytest.approx(1.55e-3 * 20.0**0.974, rel=1e-3)
    assert hf.diffusivity_m2_myr(1000.0) == pytest.approx(5.5, rel=1e-3)


def test_ages_and_degradation_of_the_visible_craters():
    w = _world({"surface_age_gyr": 3.5, "d_min_m": 10.0}, seed=5)
    cat = w.catalog((0.0, 0.0), 1500.0, min_diameter_m=10.0, visible_only=False)
    assert np.all((cat.age_gyr >= 0) & (cat.age_gyr <= 3.5 + 1e-9))
    tau = w.sfd.rate_age_gyr(cat.age_gyr)
    life = w.history.visible_lifetime_gyr(cat.diameter_m)
    obl = ~cat.visible & (tau < 0.9 * life)  # obliterated by a younger, larger crater
    assert np.mean(obl) < 0.1
    assert np.mean(cat.visible[tau > 1.05 * life]) < 0.02  # past its lifetime a crater is a ghost
    small, large = cat.age_gyr[cat.diameter_m < 30], cat.age_gyr[cat.diameter_m > 300]
    assert small.mean() < large.mean()  # equilibrium craters are the young ones


def test_power_law_without_cap_keeps_every_crater_recognisable():
    w = _world({"sfd": "power_law", "power_law_c": 0.1, "power_law_k": -2.0, "d_min_m": 10.0, "d_max_m": 1e4})
    radius = 2000.0
    every = w.catalog((0.0, 0.0), radius, visible_only=False)
    area = np.pi * radius**2
    expected = 0.1 * (10.0**-2 - 1e4**-2) * area
    assert abs(len(every) - expected) < 3 * np.sqrt(expected)
    assert _mle_slope(every.diameter_m, 10.0) == pytest.approx(-2.0, abs=0.1)
    # no equilibrium cap: no crater degrades past recognition (the oldest reach d/D 0.05);
    # only those whose centre a younger, larger crater's cavity covers are gone (~25 % for
    # this density, above Trask's)
    assert np.mean(every.depth_m / every.diameter_m >= 0.049) > 0.99
    vis = w.catalog((0.0, 0.0), radius)
    assert 0.6 < len(vis) / len(every) < 0.9


def test_user_table(tmp_path):
    d = np.geomspace(5.0, 5000.0, 30)
    p = tmp_path / "sfd.csv"
    p.write_text("D_m,N_cum_per_m2\n" + "\n".join(f"{float(x)!r},{float(0.05 * x**-1.8)!r}" for x in d))
    w = _world({"sfd": "table", "table_path": str(p), "d_min_m": 10.0, "d_max_m": 5000.0})
    radius = 1500.0
    cat = w.catalog((0.0, 0.0), radius, visible_only=False)
    e = 0.05 * (10.0**-1.8 - 5000.0**-1.8) * np.pi * radius**2
    assert abs(len(cat) - e) < 3 * np.sqrt(e)
    assert _mle_slope(cat.diameter_m, 10.0) == pytest.approx(-1.8, abs=0.1)


def test_table_errors(tmp_path):
    p = tmp_path / "bad.csv"
    p.write_text("D,N\n1,2\n")
    with pytest.raises(ConfigError, match="D_m, N_cum_per_m2"):
        _world({"sfd": "table", "table_path": str(p)})
    q = tmp_path / "short.csv"
    q.write_text("D_m,N_cum_per_m2\n10,0.001\n100,0.00001\n")
    with pytest.raises(ConfigError, match="outside the table range"):
        _world({"sfd": "table", "table_path": str(q), "d_min_m": 2.0, "d_max_m": 100.0})
