"""Crater labels: exact image conics, the crater-id mask, and a rendered bowl's rim."""

from __future__ import annotations

import math

import numpy as np
import pytest
from render_testkit import bowl_patch, catalog_at_site

from lunarsim.frames import SiteFrame
from lunarsim.render import tolerances as tol
from lunarsim.render.camera import Camera, Pose
from lunarsim.render.config import RenderConfig
from lunarsim.render.labels import (
    LABEL_COLUMNS,
    CraterGeometry,
    crater_labels,
    ellipse_from_conic,
    fit_ellipse_conic,
    write_labels_csv,
)  # fmt: skip
from lunarsim.render.sun import Sun

SITE = SiteFrame.at_latlon(0.2, 0.5)
SUN = Sun.from_elevation_azimuth(math.radians(20), math.radians(90))


def test_conic_passes_through_projected_rim_points():
    cam = Camera.from_fov(640, 480, math.radians(50))
    pose = Pose.from_view([0, 0, 0], 3000.0, math.radians(35), math.radians(40))
    cat = catalog_at_site(SITE, [[100.0, -50.0, 3.0], [-300, 200, -1]], [150.0, 60.0], [100.0, 60.0], [0.4, 0.0])
    t = crater_labels(cat, cam, pose, SITE, SUN)
    assert list(t) == list(LABEL_COLUMNS) and len(t["crater_id"]) == 2
    geom = CraterGeometry.from_catalog(cat, SITE)
    rim = geom.rim_points(32)
    for k in range(2):
        uv = cam.project(pose.cam_from_site(rim[k]))
        c = np.array([[t["c00"][k], t["c01"][k], t["c02"][k]], [t["c01"][k], t["c11"][k], t["c12"][k]],
                      [t["c02"][k], t["c12"][k], t["c22"][k]]])  # fmt: skip
        assert np.linalg.det(c) == pytest.approx(-1.0)
        x = np.column_stack([uv, np.ones(len(uv))])
        q = np.einsum("ni,ij,nj->n", x, c, x)
        # On the conic: the algebraic residual is tiny relative to its gradient.
        grad = np.linalg.norm(2 * (x @ c)[:, :2], axis=1)
        assert np.max(np.abs(q) / grad) < 1e-6
        # Perspective: the ellipse centre is not the projected 3-D centre (but close).
        d = np.hypot(t["u_px"][k] - t["u_center_px"][k], t["v_px"][k] - t["v_center_px"][k])
        assert 0 < d < 0.1 * t["a_px"][k]
    assert np.all(t["a_px"] >= t["b_px"]) and np.all((t["angle_rad"] >= 0) & (t["angle_rad"] < np.pi))


def test_nadir_circle_is_a_circle_of_radius_f_r_over_h():
    cam = Camera.from_fov(256, 256, math.radians(40))
    pose = Pose.from_view([0, 0, 0], 2000.0)
    t = crater_labels(catalog_at_site(SITE, [[0, 0, 0]], 100.0), cam, pose, SITE, SUN)
    r = cam.fx * 100.0 / 2000.0
    assert t["a_px"][0] == pytest.approx(r, rel=1e-9) and t["b_px"][0] == pytest.approx(r, rel=1e-9)
    assert t["u_px"][0] == pytest.approx(cam.cx) and t["v_px"][0] == pytest.approx(cam.cy)
    assert t["incidence_deg"][0] == pytest.approx(70.0, abs=1e-6)
    assert t["diameter_px"][0] == pytest.approx(2 * r)


def test_ellipse_fit_and_conic_round_trip():
    rng = np.random.default_rng(0)
    u0, v0, a, b, ang = 30.0, -12.0, 9.0, 4.0, 2.5
    s = np.linspace(0, 2 * np.pi, 50, endpoint=False)
    pts = np.column_stack([a * np.cos(s), b * np.sin(s)])
    rot = np.array([[np.cos(ang), -np.sin(ang)], [np.sin(ang), np.cos(ang)]])
    pts = pts @ rot.T + [u0, v0]
    e = ellipse_from_conic(fit_ellipse_conic(pts[None] + 0 * rng.normal(size=pts.shape)))
    np.testing.assert_allclose([e["u"][0], e["v"][0], e["a"][0], e["b"][0], e["angle"][0]],
                               [u0, v0, a, b, ang], atol=1e-8)  # fmt: skip


def test_crater_id_mask_prefers_the_smallest_nested_crater():
    cat = catalog_at_site(SITE, [[0, 0, 0], [20, 0, 0], [200, 0, 0]], [100.0, 10.0, 30.0], ids=[7, 8, 9])
    geom = CraterGeometry.from_catalog(cat, SITE)
    pts = np.array([[0, 0, -20.0], [21, 1, -5], [95, 0, 0], [105, 0, 0], [200, 25, 0], [200, 35, 0]])
    np.testing.assert_array_equal(geom.id_at(pts), [7, 8, 7, -1, 9, -1])


@pytest.fixture(scope="module")
def bowl_frame():
    """A paraboloid bowl (R = 40 m, depth 16 m) under a low eastern sun, nadir view."""
    from lunarsim.render import backend
    from lunarsim.render.renderer import Renderer

    mi = backend.init()
    patch = bowl_patch(240.0, 241, 40.0, 16.0)
    cam = Camera.from_fov(128, 128, math.radians(60))
    sun = Sun.from_elevation_azimuth(math.radians(15), math.radians(90), model="point")
    diffuse = mi.load_dict({"type": "diffuse", "reflectance": {"type": "uniform", "value": 0.2}})
    cat = catalog_at_site(patch.site, [[0, 0, 0]], 40.0, ids=[42])
    r = Renderer(None, patch, camera=cam, sun=sun, bsdf=diffuse, render=RenderConfig(spp=4), catalog=cat)
    pose = Pose.from_view([0, 0, 0], 120.0)
    frame = r.render_frame(pose)
    return r, pose, frame


def test_rendered_bowl_shadow_edge_lies_on_the_labelled_rim(bowl_frame):
    r, pose, frame = bowl_frame
    t = frame.labels
    assert t["crater_id"].tolist() == [42] and t["visible"][0]
    img = frame.radiance
    row = int(round(t["v_px"][0]))
    plain = np.median(img[row, -10:])
    # From the sunlit plain on the east (right), walk west to the first dark pixel.
    prof = img[row]
    u_rim_east = t["u_px"][0] + t["a_px"][0]
    cols = np.arange(len(prof))
    east = cols > t["u_px"][0]
    dark = east & (prof < 0.5 * plain)
    edge = cols[dark].max() + 0.5  # boundary between the last dark and the first lit pixel
    assert abs(edge - u_rim_east) <= tol.EDGE_PX
    assert 0.05 < t["shadow_fraction"][0] < 0.95
    assert t["rim_visible_fraction"][0] == 1.0
    # The crater-id layer marks the inside of the rim.
    cid = frame.ground_truth.crater_id
    assert cid[row, int(t["u_px"][0])] == 42 and cid[0, 0] == -1


def test_labels_csv(tmp_path, bowl_frame):
    _, _, frame = bowl_frame
    p = write_labels_csv(frame.labels, tmp_path / "labels.csv")
    lines = p.read_text().splitlines()
    assert lines[0].split(",") == list(LABEL_COLUMNS) and lines[1].startswith("42,")


def test_vectorised_crater_id_matches_the_painting_rule():
    """id_at (grid-binned pairs) equals painting the rims one by one, largest first, for
    nested, overlapping, tilted and off-grid ellipses (incl. equal areas and far points)."""
    rng = np.random.default_rng(11)
    k = 300
    centers = np.column_stack([rng.uniform(-500, 500, (k, 2)), rng.uniform(-5, 5, k)])
    a = np.exp(rng.uniform(np.log(2.0), np.log(150.0), k))
    a[:20] = 10.0  # equal areas: the later row wins
    b = a * rng.uniform(0.5, 1.0, k)
    b[:20] = 10.0
    cat = catalog_at_site(SITE, centers, a, b, rng.uniform(0, np.pi, k), ids=np.arange(100, 100 + k))
    geom = CraterGeometry.from_catalog(cat, SITE)
    pts = np.column_stack([rng.uniform(-700, 700, (20000, 2)), rng.uniform(-60, 60, 20000)])
    pts[:50] = centers[:50] + [0.3, -0.2, 0.0]  # on crater centres
    got, ref = geom.id_at(pts), geom.id_at_reference(pts)
    np.testing.assert_array_equal(got, ref)
    assert (got >= 0).mean() > 0.3 and len(np.unique(got)) > 100


def test_labels_of_degraded_craters_describe_the_rim_crest_the_terrain_shows():
    """A degraded crater's crest lies outside its fresh rim (diffusion): the label ellipse is
    the crest measured on the DEM, and the fresh diameter is kept in its own column."""
    from lunarsim.terrain import World
    from lunarsim.terrain import analysis as A

    w = World({"relief": {"enabled": False}, "boulders": {"enabled": False}, "maturity": {"enabled": False}}, 1)
    d = 100.0
    life = float(w.history.visible_lifetime_gyr(d))
    pop = w.make_population([0.0], [0.0], [d], [float(w.sfd.clock_age_gyr(0.8 * life))])
    p = w.patch((0.0, 0.0), 6 * d, 1.0, population=pop)
    cat = p.catalog
    m = A.measure_craters(p, cat, crest="mean")
    assert cat.crest_diameter_m[0] > 1.25 * d  # well outside the fresh rim
    assert m.crest_diameter_m[0] == pytest.approx(cat.crest_diameter_m[0], rel=0.05)
    cam = Camera.from_fov(256, 256, math.radians(40))
    pose = Pose.from_view([0.0, 0.0, 0.0], 1500.0)
    t = crater_labels(cat, cam, pose, p.site, SUN)
    px_per_m = cam.fx / (1500.0 - float(p.site.from_pf(cat.center_pf)[0, 2]))
    assert t["diameter_px"][0] == pytest.approx(m.crest_diameter_m[0] * px_per_m, rel=0.05)
    assert t["catalog_diameter_px"][0] == pytest.approx(d * px_per_m, rel=0.01)
    assert t["visible"][0]  # recognisable: d/D above the threshold at 0.8 of its lifetime
