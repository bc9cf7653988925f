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


def _cells_seen(terrain, position_site):
    """Cell [m] of the finest clipmap level whose window holds each surface point (N, 3)."""
    cell = np.full(len(position_site), np.nan)
    for lv in reversed(terrain.levels):  # coarsest first: finer levels overwrite
        x, y = position_site[:, 0], position_site[:, 1]
        inside = (x >= lv.x_m[0]) & (x <= lv.x_m[-1]) & (y >= lv.y_m[0]) & (y <= lv.y_m[-1])
        cell[inside] = lv.resolution_m
    return cell


def test_render_clipmap_is_fitted_to_the_view_cell_within_the_pixel_footprint():
    """``lunarsim render`` at 80 deg (to the horizon): the clipmap's windows are fitted to the frustum as the
    dataset's are (issue 11 item 7): wherever the terrain is coarser than the finest cell,
    its cell is at most ~1.5 pixels at the slant range (centred squares of 60 cells, the old
    build, gave 2.5-5 px), and the sky pixels see nothing."""
    from lunarsim.config import load_scenario
    from lunarsim.render.camera import Camera
    from lunarsim.render.output import scenario_terrain
    from lunarsim.render.renderer import Renderer

    sets = ["seed=3", "render.spp=1", "camera.width_px=40", "camera.height_px=30", "camera.fov_deg=30",
            "render.patch_extent_m=1200", "render.patch_resolution_m=20", "camera.view.altitude_m=900",
            "camera.view.off_nadir_deg=80"]
    sc = load_scenario(None, sets)
    _, poses, terrain = scenario_terrain(sc)
    assert len(terrain.levels) >= 2
    gt = Renderer(sc, terrain).ground_truth(poses[0])
    seen = np.isfinite(gt.range_m.ravel())
    dip = _view_rays_depression_deg(sets, 40, 30).ravel()
    assert seen[dip > 3.0].all() and not seen[dip < -1.0].any()
    cell = _cells_seen(terrain, gt.position_site.reshape(-1, 3)[seen])
    footprint = gt.range_m.ravel()[seen] / Camera.from_config(sc.camera).fx
    coarse = cell > 20.0
    assert coarse.sum() > 100  # much of the view is beyond the finest level
    assert np.all(cell[coarse] <= 1.5 * 1.1 * footprint[coarse]), np.max(cell[coarse] / footprint[coarse])


def test_serve_clipmap_holds_every_direction_from_the_camera():
    """``lunarsim serve``'s clients turn the camera: its clipmap is fitted to every direction
    from the scenario view's position (fit="around"), so a view turned 180 deg still sees
    terrain in every pixel below the horizon."""
    from scipy.spatial.transform import Rotation

    from lunarsim.config import load_scenario
    from lunarsim.render.camera import Camera, Pose
    from lunarsim.render.output import scenario_terrain
    from lunarsim.render.renderer import Renderer

    sets = ["seed=3", "render.spp=1", "camera.width_px=40", "camera.height_px=30", "camera.fov_deg=30",
            "render.patch_extent_m=1200", "render.patch_resolution_m=20", "camera.view.altitude_m=900",
            "camera.view.off_nadir_deg=60"]
    sc = load_scenario(None, sets)
    _, poses, terrain = scenario_terrain(sc, fit="around")
    turn = Rotation.from_euler("z", 180.0, degrees=True)
    back = Pose(turn * poses[0].site_from_cam, poses[0].position_site)
    gt = Renderer(sc, terrain).ground_truth(back)
    seen = np.isfinite(gt.range_m.ravel())
    cam = Camera.from_config(sc.camera)
    _, d = cam.rays(cam.pixel_centers(), back)
    dip = np.degrees(-np.arcsin(d[:, 2] / np.linalg.norm(d, axis=1)))
    assert dip.max() > 3.0
    assert seen[dip > 3.0].all(), f"{np.count_nonzero((dip > 3.0) & ~seen)} pixels below the horizon see no terrain"
    assert not seen[dip < -1.0].any()
