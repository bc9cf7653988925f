"""The content-keyed cache of Monte Carlo study contexts (lunarsim.nav.montecarlo.cached_context):
a hit returns the context a fresh build gives, the key follows the scenario, the settings and
the code (not the run count), a damaged entry is rebuilt, and a study's tables do not depend on
where its context came from."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from lunarsim.config import load_scenario
from lunarsim.nav import montecarlo as MC

REPO = Path(__file__).resolve().parents[2]
SETS = ["camera.width_px=256", "camera.height_px=256", "nav.montecarlo.start=300", "nav.montecarlo.end=306",
        "nav.montecarlo.record_step_s=0.5", "nav.montecarlo.series_step_s=1.0"]


@pytest.fixture(scope="module")
def sc():
    return load_scenario(REPO / "configs" / "powered_descent.yaml", SETS)


def _same_context(a: MC.Context, b: MC.Context) -> None:
    for name in ("record_t", "truth_q_i", "truth_p_i", "truth_v_i", "site_from_i", "site_origin"):
        assert np.array_equal(getattr(a, name), getattr(b, name)), name
    assert np.array_equal(a.scene.imu_dv, b.scene.imu_dv) and np.array_equal(a.scene.st_t, b.scene.st_t)
    assert len(a.scene.images) == len(b.scene.images) > 0
    for x, y in zip(a.scene.images, b.scene.images, strict=True):
        assert np.array_equal(x.crater_id, y.crater_id) and np.array_equal(x.uv, y.uv)
    assert a.filter_config == b.filter_config and a.meta == b.meta


def test_cache_hit_equals_a_fresh_build(sc, tmp_path, monkeypatch):
    cfg = sc.nav.montecarlo.model_copy(update={"runs": 2})
    fresh = MC.build_context(sc, cfg)
    a, hit_a = MC.cached_context(sc, cfg, tmp_path)
    files = list((tmp_path / "montecarlo").glob("context_*.pkl"))
    assert not hit_a and len(files) == 1
    b, hit_b = MC.cached_context(sc, cfg.model_copy(update={"runs": 7}), tmp_path, filter_fn=len)
    assert hit_b and b.filter_fn is len  # the run count is not in the key; filter_fn is the caller's
    _same_context(fresh, a)
    _same_context(fresh, b)
    # another setting, another scenario or other code: a miss
    _, hit = MC.cached_context(sc, cfg.model_copy(update={"record_step_s": 1.0}), tmp_path)
    assert not hit
    sc2 = load_scenario(REPO / "configs" / "powered_descent.yaml", SETS + [f"seed={int(sc.seed) + 1}"])
    assert MC.context_key(sc2, cfg) != MC.context_key(sc, cfg)
    monkeypatch.setattr(MC, "code_key", lambda: "another-version")
    _, hit = MC.cached_context(sc, cfg, tmp_path)
    assert not hit
    monkeypatch.undo()
    # a damaged entry is rebuilt (and replaced)
    files[0].write_bytes(b"not a pickle")
    c, hit = MC.cached_context(sc, cfg, tmp_path)
    assert not hit
    _same_context(fresh, c)
    assert MC.cached_context(sc, cfg, tmp_path)[1]


def test_study_tables_do_not_depend_on_the_cache(sc, tmp_path):
    from test_montecarlo import constant_filter

    cfg = sc.nav.montecarlo.model_copy(update={"runs": 2})
    kw = dict(filter_fn=constant_filter, figures=False, workers=1)
    s0 = MC.run_study(sc, cfg, tmp_path / "plain", **kw)
    s1 = MC.run_study(sc, cfg, tmp_path / "first", cache_dir=tmp_path / "cache", **kw)
    s2 = MC.run_study(sc, cfg, tmp_path / "second", cache_dir=tmp_path / "cache", **kw)
    assert (s0["time_s"]["context_cached"], s1["time_s"]["context_cached"], s2["time_s"]["context_cached"]) == (
        False, False, True)
    ref = (tmp_path / "plain" / "runs.csv").read_bytes()
    assert (tmp_path / "first" / "runs.csv").read_bytes() == ref == (tmp_path / "second" / "runs.csv").read_bytes()
