"""Monte Carlo studies (lunarsim.nav.montecarlo): chi-square bounds, determinism across worker
counts, resume / foreign folders, TUM files, the CLI's bad input, one real-filter study."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from scipy.stats import chi2

from lunarsim.cli import main
from lunarsim.config import load_scenario
from lunarsim.datasets.trajectory import trajectory_from_scenario
from lunarsim.errors import OutputError
from lunarsim.nav import montecarlo as MC

REPO = Path(__file__).resolve().parents[2]
SETS = ["camera.width_px=256", "camera.height_px=256", "nav.montecarlo.start=300", "nav.montecarlo.end=312",
        "nav.montecarlo.record_step_s=0.5", "nav.montecarlo.series_step_s=1.0"]


def constant_filter(init, imu, measurements, *, config, imu_config, camera=None, raycast=None, phase_at=None,
                    j2=False, body=None, record_times=None):
    """Test-only stand-in for lunarsim.nav.ekf.run_filter: holds the initial estimate and
    covariance (no propagation, no updates). Enough for formats and determinism."""
    from lunarsim.nav.ekf import FilterResult

    m = len(record_times)
    rep = lambda x: np.repeat(np.asarray(x, float)[None], m, axis=0)  # noqa: E731
    return FilterResult(np.asarray(record_times, float), rep(init.q_inertial_from_body), rep(init.position_i),
                        rep(init.velocity_i), rep(init.gyro_bias), rep(init.accel_bias), rep(init.cov),
                        [{"kind": "crater", "dof": 2, "nis": 1.0 + 0.1 * len(measurements) % 3, "accepted": True}])


@pytest.fixture(scope="module")
def study():
    sc = load_scenario(REPO / "configs" / "powered_descent.yaml", SETS)
    traj = trajectory_from_scenario(sc)
    cfg = sc.nav.montecarlo.model_copy(update={"runs": 3})
    ctx = MC.build_context(sc, cfg, trajectory=traj)
    return sc, cfg, traj, ctx.scene


def test_nees_bounds_match_chi2():
    lo, hi = MC.nees_bounds(50, 3)
    assert (round(lo, 2), round(hi, 2)) == (2.36, 3.72)  # REFERENCE.md
    for m, n in ((1, 3), (100, 6), (7, 1)):
        lo, hi = MC.nees_bounds(m, n)
        assert lo == pytest.approx(chi2.ppf(0.025, m * n) / m) and hi == pytest.approx(chi2.ppf(0.975, m * n) / m)
    with pytest.raises(ValueError):
        MC.nees_bounds(0, 3)


def test_same_runs_csv_for_1_and_2_workers_and_resume(study, tmp_path):
    sc, cfg, traj, scene = study
    kw = dict(scene=scene, trajectory=traj, filter_fn=constant_filter, figures=False)
    s1 = MC.run_study(sc, cfg, tmp_path / "w1", workers=1, **kw)
    s2 = MC.run_study(sc, cfg, tmp_path / "w2", workers=2, **kw)
    a = (tmp_path / "w1" / "runs.csv").read_bytes()
    assert a == (tmp_path / "w2" / "runs.csv").read_bytes()
    assert (tmp_path / "w1" / "series.csv").read_bytes() == (tmp_path / "w2" / "series.csv").read_bytes()
    assert s1["final_pos_site"] == s2["final_pos_site"]
    assert len(a.decode().splitlines()) == 1 + cfg.runs
    # the initial errors are the dispersion: NEES of a constant estimate at t0 is chi2(3)-like
    man = json.loads((tmp_path / "w1" / "manifest.json").read_text())
    assert man["seeds"]["stage"] == MC.STAGE and man["study_key"] == s1["study_key"]
    # resume: nothing redone, same bytes
    (tmp_path / "w1" / "runs.csv").unlink()
    s3 = MC.run_study(sc, cfg, tmp_path / "w1", workers=1, **kw)
    assert s3["time_s"]["runs_done_now"] == 0 and (tmp_path / "w1" / "runs.csv").read_bytes() == a
    # another study in the same folder is refused
    with pytest.raises(OutputError, match="another Monte Carlo study"):
        MC.run_study(sc, cfg.model_copy(update={"runs": 4}), tmp_path / "w1", **kw)
    (tmp_path / "junk").mkdir()
    (tmp_path / "junk" / "x.txt").write_text("x")
    with pytest.raises(OutputError, match="not a Monte Carlo study folder"):
        MC.run_study(sc, cfg, tmp_path / "junk", **kw)


def test_tum_files(study, tmp_path):
    sc, cfg, traj, scene = study
    MC.run_study(sc, cfg.model_copy(update={"runs": 1}), tmp_path, scene=scene, trajectory=traj,
                 filter_fn=constant_filter, figures=False)
    for name in ("run_0000.txt", "truth.txt"):
        lines = (tmp_path / "tum" / name).read_text().splitlines()
        assert lines[0].startswith("# timestamp tx ty tz qx qy qz qw")
        rows = np.array([[float(v) for v in ln.split()] for ln in lines[1:]])
        assert rows.shape[1] == 8 and np.all(np.diff(rows[:, 0]) > 0)
        assert np.allclose(np.linalg.norm(rows[:, 4:], axis=1), 1.0, atol=1e-6)
    truth = np.loadtxt(tmp_path / "tum" / "truth.txt")
    # site frame: the truth's position matches the trajectory in site ENU
    p, _ = traj.camera_pose(truth[0, 0])
    assert np.allclose(truth[0, 1:4], traj.site.from_pf(p[0]), atol=1e-3)


def test_aggregate_known_errors():
    rng = np.random.default_rng(0)
    m, n = 200, 400
    res = []
    for _ in range(m):
        e = rng.standard_normal((n, 3)) * 2.0
        r = {"t": np.arange(n, dtype=float), "err_pos_site": e, "err_vel_site": e * 0.01, "err_att_body": e * 1e-5,
             "sig_pos_site": np.full((n, 3), 2.0), "sig_vel_site": np.full((n, 3), 0.02),
             "sig_att_body": np.full((n, 3), 2e-5), "nis_kind": np.array(["crater"]),
             "nis_stats": np.array([[1.0, 1.0, 1.0, 1.0]]), "times": np.array([0.0, 0.0])}
        for b, d in (("attitude", 3), ("position", 3), ("velocity", 3), ("biases", 6)):
            r[f"nees_{b}"] = chi2.rvs(d, size=n, random_state=rng)
        res.append(r)
    s, env = MC.aggregate(res)
    assert s["final_pos_site"]["three_sigma_axis_m"] == pytest.approx([6.0] * 3, rel=0.15)
    assert 0.9 < s["nees_position"]["inside_fraction"] <= 1.0  # 0.95 expected
    assert np.allclose(env["pos_site_sigma"], 2.0) and np.allclose(env["pos_site_std"], 2.0, rtol=0.25)


def test_cli_bad_input_exit_2(tmp_path, capsys):
    pd = str(REPO / "configs" / "powered_descent.yaml")
    assert main(["montecarlo", str(tmp_path / "missing.yaml"), "-o", str(tmp_path / "o")]) == 2
    assert main(["montecarlo", pd, "-o", str(tmp_path / "o"), "--runs", "0"]) == 2
    assert main(["montecarlo", pd, "-o", str(tmp_path / "o"), "--compare", "bogus"]) == 2
    assert main(["montecarlo", pd, "-o", str(tmp_path / "o"), "--set", "nav.montecarlo.start=nope"]) == 2
    assert main(["montecarlo", pd, "-o", str(tmp_path / "o"), "--fit", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "--runs = 0" in err and "--compare = 'bogus'" in err and "'nope'" in err and "--fit" in err
    assert "Traceback" not in err


def test_real_filter_study(study, tmp_path):
    pytest.importorskip("lunarsim.nav.ekf")
    sc, cfg, traj, scene = study
    s = MC.run_study(sc, cfg.model_copy(update={"runs": 2}), tmp_path, scene=scene, trajectory=traj, figures=True)
    disp = cfg.dispersion
    # 12 s of crater / star tracker / altimeter updates shrink the 1 km / 1 m/s initial errors
    assert s["final_pos_site"]["max_norm_m"] < 0.2 * disp.position_m
    assert np.isfinite(s["final_vel_site"]["max_norm_m_s"])
    assert {"crater", "star_tracker", "altimeter"} <= set(s["nis"])
    # the default filter estimates scale factors and misalignments: their NEES blocks are scored
    assert s["nees_scale_factor"]["bounds"] == pytest.approx(MC.nees_bounds(2, 6))
    assert s["nees_misalignment"]["bounds"] == pytest.approx(MC.nees_bounds(2, 12))
    assert "mean_nees_misalignment" in (tmp_path / "runs.csv").read_text().splitlines()[0]
    assert (tmp_path / "figures" / "errors_position.png").is_file() and (tmp_path / "figures" / "nees.pdf").is_file()


def test_comparison_table_and_figure(study, tmp_path):
    sc, cfg, traj, scene = study
    MC.run_comparison(sc, cfg.model_copy(update={"runs": 2}), tmp_path, "suites", filter_fn=constant_filter,
                      study_figures=False)
    lines = (tmp_path / "comparison.csv").read_text().splitlines()
    assert lines[0].split(",") == MC.COMPARISON_COLUMNS and [ln.split(",")[0] for ln in lines[1:]] == list(MC.SUITES)
    assert (tmp_path / "comparison.png").is_file() and (tmp_path / "comparison.pdf").is_file()
    assert json.loads((tmp_path / "full" / "summary.json").read_text())["kinds"] == list(MC.SUITES["full"])


def test_dask_scheduler_matches_the_process_pool(study, tmp_path):
    """The real filter on 3 tiny runs: a Dask LocalCluster writes the bytes of the process pool."""
    pytest.importorskip("distributed")
    sc, cfg, traj, scene = study
    cfg3 = cfg.model_copy(update={"runs": 3})
    kw = dict(scene=scene, trajectory=traj, figures=False, workers=2)
    MC.run_study(sc, cfg3, tmp_path / "pool", **kw)
    s = MC.run_study(sc, cfg3, tmp_path / "dask", scheduler="local", **kw)
    assert s["time_s"]["scheduler"] == "local" and s["time_s"]["runs_done_now"] == 3
    for name in ("runs.csv", "series.csv", "envelopes.csv"):
        assert (tmp_path / "pool" / name).read_bytes() == (tmp_path / "dask" / name).read_bytes(), name


def test_run_streams_are_the_registered_rng_stage():
    from lunarsim.rng import STAGES, seed_sequence

    assert MC.STAGE == STAGES["nav.montecarlo"] == 50  # the code the studies on disk used
    a, b = MC.run_rngs(7, 3)
    ref = seed_sequence(7, "nav.montecarlo", 3).spawn(2)
    assert np.array_equal(a.random(4), np.random.default_rng(ref[0]).random(4))
    assert np.array_equal(b.random(4), np.random.default_rng(ref[1]).random(4))


def test_figures_drawn_by_the_pool_workers_match_the_parent(study, tmp_path):
    """workers > 1: the idle workers draw one figure each; the PNGs are those drawn in-process."""
    sc, cfg, traj, scene = study
    kw = dict(scene=scene, trajectory=traj, filter_fn=constant_filter, figures=True)
    MC.run_study(sc, cfg, tmp_path / "w1", workers=1, **kw)
    MC.run_study(sc, cfg, tmp_path / "w2", workers=2, **kw)
    names = sorted(p.name for p in (tmp_path / "w1" / "figures").iterdir())
    assert names == sorted(p.name for p in (tmp_path / "w2" / "figures").iterdir())
    assert len(names) == 8 and not any(n.startswith(".") for n in names)
    for n in names:
        if n.endswith(".png"):
            assert (tmp_path / "w1" / "figures" / n).read_bytes() == (tmp_path / "w2" / "figures" / n).read_bytes(), n


def test_study_figures_only_draws_the_named_figures(tmp_path):
    from lunarsim.nav.montecarlo_figures import STUDY_FIGURES, study_figures

    t = np.arange(5.0)
    env = {"t": t, **{f"{q}_{s}": np.ones((5, 3)) for q in ("pos_site", "vel_site", "att_body")
                      for s in ("mean", "std", "sigma")},
           **{f"nees_position_{s}": np.full(5, v) for s, v in (("mean", 3.0), ("lo", 2.0), ("hi", 4.0))}}
    runs = [{f"err_{q}": np.zeros((5, 3)) for q in ("pos_site", "vel_site", "att_body")}]
    written = study_figures(env, runs, tmp_path, only=("velocity",))
    assert sorted(p.name for p in written) == ["errors_velocity.pdf", "errors_velocity.png"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["errors_velocity.pdf", "errors_velocity.png"]
    assert STUDY_FIGURES == ("position", "velocity", "attitude", "nees")
