"""The compiled update kernels of the EKF (:mod:`lunarsim.nav.kernels`: ``sparse_update``,
``crater_los_batch``, ``epipolar_batch``) against the numpy reference path they replace
(:func:`lunarsim.nav.ekf.kalman_update`, ``NavigationFilter(compiled=False)``): the same
decisions (gating, data snooping, consider states) and the same numbers to rounding."""

import dataclasses

import numpy as np
import pytest
from nav_filter_synthetic import (
    MODELLED,
    camera,
    descent,
    dispersed_init,
    imu_block,
    initial_cov,
    measurements,
)

from lunarsim.datasets.config import ImuConfig
from lunarsim.nav.ekf import FilterConfig, NavigationFilter, kalman_update, run_filter
from lunarsim.nav.kernels import sparse_update


def _spd(rng, n):
    a = rng.normal(size=(n, n)) * np.logspace(-3, 3, n)  # badly scaled, as a navigation state
    return a @ a.T + np.diag(np.logspace(-6, 6, n))


def _close(a, b, rtol=1e-12):
    a, b = np.asarray(a, float), np.asarray(b, float)
    assert a.shape == b.shape
    if a.size == 0:
        return
    assert np.max(np.abs(a - b)) <= rtol * max(np.max(np.abs(b)), 1e-300), np.max(np.abs(a - b)) / np.max(np.abs(b))


@pytest.mark.parametrize("case", ["accepted", "gated", "consider", "singular"])
def test_sparse_update_equals_the_dense_kalman_update(case):
    rng = np.random.default_rng(["accepted", "gated", "consider", "singular"].index(case))
    n, m = 21, 4
    p = _spd(rng, n)
    cols = np.sort(rng.choice(n, 5, replace=False)).astype(np.int64)
    hc = rng.normal(size=(m, len(cols)))
    rm = _spd(rng, m) * 1e-2
    r = rng.normal(size=m)
    if case == "singular":
        hc[:] = 0.0
        rm[:] = 0.0
    h = np.zeros((m, n))
    h[:, cols] = hc
    gate = 1e-6 if case == "gated" else np.inf
    consider = 15 if case == "consider" else None
    dx_ref, p_ref, nis_ref = kalman_update(p, r, h, rm, gate, consider_from=consider)
    status, nis, p_post, dx = sparse_update(p, cols, hc, rm, r, gate, -1 if consider is None else consider)
    if case == "singular":
        assert status == 2 and np.isnan(nis) and dx_ref is None
        return
    assert nis == pytest.approx(nis_ref, rel=1e-12)
    if case == "gated":
        assert status == 1 and dx_ref is None and p_post is p
        return
    assert status == 0
    _close(dx, dx_ref)
    _close(p_post, p_ref)
    if consider is not None:
        assert np.all(dx[consider:] == 0.0)
        _close(p_post[consider:, consider:], p[consider:, consider:])  # consider states never shrink


# ----------------------------------------------------------------------------- in the filter


@pytest.fixture(scope="module")
def setup():
    traj = descent()
    icfg = ImuConfig(rate_hz=100, **MODELLED)
    cov = initial_cov(icfg)
    rng = np.random.default_rng(3)
    blk = imu_block(traj, icfg, 0.0, 4.0 + 1e-6, seed=11)
    init, _ = dispersed_init(traj, 0.0, cov, rng)
    cam = camera(traj)
    ms = measurements(traj, cam, 0.0, blk.t[-1], rng, star_hz=0.0, alt_hz=0.0, img_hz=1.0, n_craters=16,
                      features=20)
    j2 = any(s.j2 for s in traj.segments)
    return traj, icfg, blk, init, cam, ms, j2


def _pair(setup, t, cfg):
    """Two filters (compiled, numpy reference) advanced to t: the same state to the bit."""
    traj, icfg, blk, init, cam, ms, j2 = setup
    out = []
    for compiled in (True, False):
        f = NavigationFilter(init, blk, cfg, icfg, cam, None, None, j2)
        f.advance(t)
        f.compiled = compiled
        out.append(f)
    return out


def _same_state(a, b, rtol=1e-12):
    _close(a.state.cov, b.state.cov, rtol)
    for k in ("q", "p", "v", "bg", "ba", "xi"):
        _close(getattr(a.state, k), getattr(b.state, k), rtol)
    assert len(a.updates) == len(b.updates)
    for u, w in zip(a.updates, b.updates, strict=True):
        assert {k: v for k, v in u.items() if k != "nis"} == {k: v for k, v in w.items() if k != "nis"}
        assert u["nis"] == pytest.approx(w["nis"], rel=1e-9, nan_ok=True)


@pytest.mark.parametrize("case", ["clean", "outliers", "repeated", "consider"])
def test_crater_batch_equals_the_numpy_path(setup, case):
    """Gross outliers fail their own gate; moderate ones pass it but are snooped out of the
    batch; repeated observations take the map-tie noise; with Schmidt consider states in the
    covariance their rows get no gain."""
    _, _, _, _, _, ms, _ = setup
    crater = [m for m in ms if type(m).__name__ == "CraterLosMeasurement"][1]
    cfg = FilterConfig(relative_mode="off", altimeter_normal="sphere")
    if case == "outliers":
        uv = np.array(crater.uv, float)
        uv[0] += 400.0  # fails its own gate
        uv[1:4] += np.array([4.0, -4.0])  # pass their own gate (a broad prior), not the batch
        crater = dataclasses.replace(crater, uv=uv)
    fa, fb = _pair(setup, crater.t, cfg)
    if case == "repeated":
        for f in (fa, fb):
            f.state.tie_count = {int(i): 2 for i in crater.crater_id[::2]}
    if case == "consider":
        rng = np.random.default_rng(5)
        for f in (fa, fb):  # three consider states appended, correlated with the core
            s = f.state
            n = len(s.cov)
            j = rng.normal(size=(3, n)) * 1e-3
            big = np.zeros((n + 3, n + 3))
            big[:n, :n] = s.cov
            big[n:, :n] = j @ s.cov
            big[:n, n:] = big[n:, :n].T
            big[n:, n:] = j @ s.cov @ j.T + np.eye(3)
            s.cov, s.feat_ids, s.feat_x_pf, s.feat_consider = big, [7], np.ones((1, 3)), True
            rng = np.random.default_rng(5)
    for f in (fa, fb):
        f.process(crater, 0)
    _same_state(fa, fb)
    u = fa.updates[-1]
    assert u["status"] == "accepted"
    if case == "outliers":
        assert u["n_used"] == u["n_obs"] - 4 and u["n_outliers"] == 3, u
    if case == "consider":
        prior = _pair(setup, crater.t, cfg)[0].state.cov
        assert np.all(fa.state.feat_x_pf == 1.0)  # never corrected
        _close(fa.state.cov[-3:, -3:], fb.state.cov[-3:, -3:])
        assert not np.allclose(fa.state.cov[:6, :6], prior[:6, :6])


def test_crater_batch_gated_as_a_whole(setup):
    """Every point shifted by 3 px: three pass their own gate, their batch NIS does not."""
    _, _, _, _, _, ms, _ = setup
    crater = [m for m in ms if type(m).__name__ == "CraterLosMeasurement"][2]
    cfg = FilterConfig(relative_mode="off", altimeter_normal="sphere")
    fa, fb = _pair(setup, crater.t, cfg)
    crater = dataclasses.replace(crater, uv=np.array(crater.uv, float) + 3.0)
    prior = fa.state.cov.copy()
    for f in (fa, fb):
        f.process(crater, 0)
    _same_state(fa, fb)
    u = fa.updates[-1]
    assert u["status"] == "gated" and u["n_used"] == 0 and u["dof"] == 6 and u["nis"] > u["gate"], u
    assert np.array_equal(fa.state.cov, prior)


def test_epipolar_batch_equals_the_numpy_path(setup):
    _, _, _, _, _, ms, _ = setup
    feats = [m for m in ms if type(m).__name__ == "FeatureMeasurement"]
    cfg = FilterConfig(relative_mode="epipolar", crater_mode="off", altimeter_normal="sphere")
    fa, fb = _pair(setup, feats[0].t, cfg)
    for m in feats:
        for f in (fa, fb):
            f.advance(m.t)
            f.process(m, 0)
    _same_state(fa, fb, rtol=1e-10)
    assert [u["status"] for u in fa.updates] == ["initialised"] + ["accepted"] * (len(feats) - 1)


def test_run_filter_compiled_equals_numpy(setup):
    """A short descent with crater and epipolar updates: the outputs agree to rounding."""
    traj, icfg, blk, init, cam, ms, j2 = setup
    cfg = FilterConfig(relative_mode="epipolar", altimeter_normal="sphere")
    ra, rb = (run_filter(init, blk, ms, config=cfg, imu_config=icfg, camera=cam, j2=j2, compiled=c)
              for c in (True, False))
    _close(ra.position_i, rb.position_i, 1e-13)
    _close(ra.cov, rb.cov, 1e-10)
    assert [u["status"] for u in ra.updates] == [u["status"] for u in rb.updates]
    assert {(u["kind"], u["status"]) for u in ra.updates} >= {("crater", "accepted"), ("relative", "accepted")}


@pytest.mark.parametrize("states, bias_model", [(None, "random_walk"), ([], "gauss_markov"), (["scale_factor"], "random_walk")])
def test_propagation_step_equals_the_numpy_path(setup, states, bias_model):
    """kernels.propagate_step (nominal state and covariance of a step) against integrate_group +
    discrete_transition: all IMU error states, none (Gauss-Markov core biases and the
    scale-factor inflation of the bias densities), scale factors only (misalignment inflated);
    with a clone in the covariance (cross terms)."""
    traj, _, blk, init, cam, _, j2 = setup
    icfg = ImuConfig(rate_hz=100)  # scale factors and misalignments: the inflation is non-zero
    kw = {} if states is None else {"imu_error_states": states}
    cfg = FilterConfig(bias_model=bias_model, **kw)
    fa, fb = (NavigationFilter(init, blk, cfg, icfg, cam, None, None, j2) for _ in range(2))
    fb.compiled = False
    for f in (fa, fb):
        f.advance(1.0)
        f._clone([1, 2], np.zeros((2, 2)))
        f.advance(3.37)
    assert (fa.sf_g > 0) == (states is not None)  # default: scale factors and misalignments are states
    _same_state(fa, fb, rtol=1e-12)
    assert fa.state.t == 3.37 and len(fa.state.cov) == fa.nc + 6
