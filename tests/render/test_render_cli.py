"""``lunarsim render``: a tiny world frame end to end (files exist and read back)."""

from __future__ import annotations

import json

import numpy as np

from lunarsim.cli import main


def test_render_cli_writes_preview_layers_and_labels(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 3\n", encoding="utf-8")
    out = tmp_path / "out"
    sets = ["render.spp=2", "camera.width_px=48", "camera.height_px=32", "render.patch_extent_m=1200",
            "render.patch_resolution_m=20", "camera.view.altitude_m=900", "camera.view.off_nadir_deg=20"]
    rc = main(["render", str(cfg), "-o", str(out), *[a for s in sets for a in ("--set", s)]])
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    for name in summary["files"]:
        assert (out / name).stat().st_size > 0
    import OpenEXR

    with OpenEXR.File(str(out / "frame_0000.exr")) as f:
        ch = f.channels()
        rad = ch["radiance"].pixels
        rng = ch["range_m"].pixels
    assert rad.shape == (32, 48) and rad.dtype == np.float32 and np.nanmean(rad) > 0
    assert np.nanmin(rng) > 800
    header = (out / "frame_0000_labels.csv").read_text().splitlines()[0]
    assert header.startswith("crater_id,u_px,v_px,a_px,b_px,angle_rad")


def test_render_cli_bad_input_exits_2(tmp_path, capsys):
    cfg = tmp_path / "s.yaml"
    cfg.write_text("camera: {fov_deg: 0}\n", encoding="utf-8")
    assert main(["render", str(cfg), "-o", str(tmp_path / "o")]) == 2
    assert "fov_deg" in capsys.readouterr().err


def _view_rays_depression_deg(scenario_sets, width, height):
    """Depression angle below the local horizontal [deg] of every pixel's ray (site frame)."""
    from lunarsim.config import load_scenario
    from lunarsim.render.camera import Camera, Pose

    sc = load_scenario(None, scenario_sets)
    cam = Camera.from_config(sc.camera)
    v = sc.camera.view
    pose = Pose.from_view(np.zeros(3), v.altitude_m, v.off_nadir, v.azimuth)
    uv = cam.pixel_centers()
    _, d = cam.rays(uv, pose)
    return np.degrees(-np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1))).reshape(height, width)


def test_oblique_and_near_horizon_views_see_terrain_to_the_horizon(tmp_path, capsys):
    """Issue 11 item 7: at 60 deg off-nadir the patch's straight edge with black beyond it was
    in view; the clipmap reaches the horizon. Every pixel whose ray dips more than the horizon
    (1.8 deg at 900 m) plus a margin must see terrain, at 60 and 84 deg off-nadir."""
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 3\n", encoding="utf-8")
    for off_nadir in (60, 84):
        out = tmp_path / f"out{off_nadir}"
        sets = ["render.spp=1", "camera.width_px=40", "camera.height_px=30", "camera.fov_deg=30",
                "render.patch_extent_m=1200", "render.patch_resolution_m=20", "camera.view.altitude_m=900",
                f"camera.view.off_nadir_deg={off_nadir}"]
        rc = main(["render", str(cfg), "-o", str(out), *[a for s in sets for a in ("--set", s)]])
        assert rc == 0
        summary = json.loads(capsys.readouterr().out)
        assert summary["terrain_levels"] > 1
        p = np.load(out / "frame_0000_position_pf.npy")
        seen = np.isfinite(p[..., 0])
        dip = _view_rays_depression_deg(sets, 40, 30)
        below = dip > 3.0
        assert below.any()
        assert seen[below].all(), f"{off_nadir} deg: {np.count_nonzero(below & ~seen)} pixels below the horizon see no terrain"
        if off_nadir == 84:
            assert (~seen[dip < -1.0]).all()  # the sky stays black
