"""Known-answer tests of the white / persistent split of crater centre errors."""

import numpy as np
import pytest

from lunarsim.errors import InputError
from lunarsim.nav.centre_errors import centre_error_components, split_centre_noise


def _synthetic(kappa, white, n_craters=600, n_obs=6, seed=3, p0=0.0):
    """Observations e_ij = p_i + w_ij with p_i ~ N(0, p0^2 + (kappa r_i)^2), w ~ N(0, white^2)."""
    rng = np.random.default_rng(seed)
    r_c = rng.uniform(3.0, 20.0, n_craters)  # radius [px] of each crater
    p = rng.standard_normal((n_craters, 2)) * np.sqrt(p0**2 + (kappa * r_c) ** 2)[:, None]
    ids = np.repeat(np.arange(n_craters) + 10_000, n_obs)
    e = p[ids - 10_000] + rng.standard_normal((len(ids), 2)) * white
    return ids, e, r_c[ids - 10_000]


def test_components_recover_known_white_and_persistent_parts():
    ids, e, r = _synthetic(kappa=0.1, white=0.5)
    c = centre_error_components(ids, e, r)
    assert c.n_craters == 600 and c.n_obs == 3600
    # 3600 x 2 within-crater terms: white sigma to ~1.5 %; persistent from 600 craters: ~5 %
    assert c.white_sigma_px == pytest.approx(0.5, rel=0.04)
    assert c.persistent_fraction == pytest.approx(0.1, rel=0.1)


def test_components_with_a_constant_term_recover_both_persistent_parts():
    ids, e, r = _synthetic(kappa=0.07, white=0.5, p0=0.6, n_craters=3000, n_obs=4, seed=5)
    c = centre_error_components(ids, e, r, constant_term=True)
    assert c.white_sigma_px == pytest.approx(0.5, rel=0.03)
    assert c.persistent_px == pytest.approx(0.6, rel=0.15)
    assert c.persistent_fraction == pytest.approx(0.07, rel=0.1)
    # the one-parameter model folds the constant into the fraction: too large
    assert centre_error_components(ids, e, r).persistent_fraction > 0.075
    assert centre_error_components(ids, e, r).persistent_px == 0.0


def test_components_white_only_gives_no_persistent_part():
    # the s^2 / n_i correction of the crater means: without it kappa would come out ~0.05
    ids, e, r = _synthetic(kappa=0.0, white=1.0, n_obs=3)
    c = centre_error_components(ids, e, r)
    assert c.white_sigma_px == pytest.approx(1.0, rel=0.05)
    assert c.persistent_fraction < 0.02


def test_components_leave_out_single_observations_and_reject_bad_input():
    ids, e, r = _synthetic(kappa=0.1, white=0.5, n_craters=50, n_obs=2)
    ids2 = np.r_[ids, [1, 2, 3]]
    e2 = np.r_[e, np.full((3, 2), 100.0)]  # craters seen once: cannot be split, not used
    r2 = np.r_[r, [5.0, 5.0, 5.0]]
    a, b = centre_error_components(ids, e, r), centre_error_components(ids2, e2, r2)
    assert a == b
    with pytest.raises(InputError, match="observed twice"):
        centre_error_components([1, 2], np.zeros((2, 2)), [3.0, 3.0])
    with pytest.raises(InputError, match="radius_px"):
        centre_error_components([1, 1], np.zeros((2, 2)), [3.0])


def test_split_known_answer():
    # frame total 1.0 px; persistent (0.1 r)^2 with r = 3, 4 px: mean 0.125 px^2 -> white sqrt(0.875)
    white, lm = split_centre_noise(1.0, radius_m=[30.0, 40.0], radius_px=[3.0, 4.0], persistent_fraction=0.1,
                                   floor_px=0.2, catalog_sigma_m=2.0)
    assert np.allclose(white, np.sqrt(1.0 - 0.125))
    assert np.allclose(lm, np.sqrt(4.0 + np.array([3.0, 4.0]) ** 2))
    # constant part: 0.5 px at 2 m/px -> 1 m on the ground
    white, lm = split_centre_noise(1.0, [30.0], [3.0], persistent_fraction=0.1, floor_px=0.2, persistent_px=0.5,
                                   metres_per_px=[2.0])
    assert np.allclose(white, np.sqrt(1.0 - 0.25 - 0.09))
    assert np.allclose(lm, np.sqrt(9.0 + 1.0))
    # the floor holds when the persistent part would take everything
    white, _ = split_centre_noise(0.5, [300.0], [30.0], persistent_fraction=0.1, floor_px=0.4)
    assert np.allclose(white, 0.4)
    with pytest.raises(InputError, match="metres_per_px"):
        split_centre_noise(1.0, [30.0], [3.0], persistent_fraction=0.1, floor_px=0.2, persistent_px=0.5)
