"""World patches: determinism, LOD agreement, georeference, meshes, catalog, bad input."""

import numpy as np
import pytest

from lunarsim.errors import ConfigError, InputError, LunarsimError
from lunarsim.frames import latlon_to_pf
from lunarsim.terrain import CraterCatalog, HeightPatch, Mesh, World

CENTER = (0.01, -0.02)


FAST = {"relief": {"roughness_target": "relief"}}


@pytest.fixture(scope="module")
def world():
    return World(FAST, 11)


def test_same_seed_same_bytes_different_seed_differs(world):
    a = world.patch(CENTER, 300.0, 1.0)
    b = World(FAST, 11).patch(CENTER, 300.0, 1.0)
    c = World(FAST, 12).patch(CENTER, 300.0, 1.0)
    assert a.heights.tobytes() == b.heights.tobytes()
    assert np.array_equal(a.crater_ids, b.crater_ids)
    assert a.heights.dtype == np.float32 and a.heights.shape == (301, 301)
    assert np.sqrt(np.mean((a.heights - c.heights) ** 2)) > 0.5
    assert a.albedo is not None and a.albedo.shape == a.heights.shape
    assert a.albedo.tobytes() == b.albedo.tobytes()


def test_order_of_requests_does_not_matter():
    w1, w2 = World(FAST, 5), World(FAST, 5)
    w1.patch((0.02, 0.02), 400.0, 2.0)  # warm caches with another place first
    assert w1.patch(CENTER, 200.0, 1.0).heights.tobytes() == w2.patch(CENTER, 200.0, 1.0).heights.tobytes()


def test_coarse_patches_stamp_a_subset_of_the_fine_craters(world):
    fine = world.patch(CENTER, 512.0, 1.0)
    coarse = world.patch(CENTER, 512.0, 4.0)
    assert np.allclose(fine.x_m[::4], coarse.x_m)
    # level of detail: craters of at least 2 cells; the coarse ones are in the fine patch but
    # for a few centred outside whose (wider, more band-limited) coarse window just reaches in
    extra = set(coarse.crater_ids) - set(fine.crater_ids)
    assert len(extra) <= 0.05 * len(coarse.crater_ids)
    assert fine.lod["min_crater_diameter_m"] == 2.0 and coarse.lod["min_crater_diameter_m"] == 8.0


def test_catalog_is_patch_independent_and_georeferenced(world, tmp_path):
    p = world.patch(CENTER, 300.0, 1.0)
    cat = world.patch_catalog(p)
    assert isinstance(cat, CraterCatalog) and len(cat) == p.crater_ids.size > 0
    big = world.catalog(CENTER, 1000.0, min_diameter_m=2.0, visible_only=False)
    common, i1, i2 = np.intersect1d(cat.id, big.id, return_indices=True)
    assert common.size == len(cat)
    for name in ("diameter_m", "a_m", "b_m", "angle_rad", "age_gyr", "degradation"):
        assert np.array_equal(getattr(cat, name)[i1], getattr(big, name)[i2]), name
    # visibility as the patch shows the crater (its level of detail) and analytic agree for
    # craters many cells across
    wide = cat.diameter_m[i1] >= 10.0
    assert np.mean(cat.visible[i1][wide] == big.visible[i2][wide]) > 0.95
    u1 = cat.center_pf[i1] / np.linalg.norm(cat.center_pf[i1], axis=1, keepdims=True)
    u2 = big.center_pf[i2] / np.linalg.norm(big.center_pf[i2], axis=1, keepdims=True)
    assert np.abs(u1 - u2).max() < 1e-12  # same centres on the sphere
    # the patch catalog's rim plane is the patch's mean height along the rim crest: the
    # analytic estimate (relief at D / 8 + crater layer) is close to it
    dh = np.linalg.norm(cat.center_pf[i1], axis=1) - np.linalg.norm(big.center_pf[i2], axis=1)
    assert np.median(np.abs(dh) / cat.diameter_m[i1]) < 0.04
    # crest diameters: degraded crests move out, fresh ones stay at D; recognisable craters
    # many cells across keep their crest within 1.9 D
    assert np.all(cat.crest_diameter_m >= 0.99 * cat.diameter_m)
    sharp = cat.visible & (cat.diameter_m >= 10.0)
    assert np.all(cat.crest_diameter_m[sharp] <= 1.9 * cat.diameter_m[sharp])
    f = cat.to_csv(tmp_path / "cat.csv")
    back = CraterCatalog.from_csv(f)
    for name in ("id", "lat_rad", "center_pf", "diameter_m", "age_gyr", "a_m", "angle_rad", "crest_diameter_m", "visible"):
        assert np.array_equal(getattr(back, name), getattr(cat, name))
    q = cat.query(min_diameter_m=10.0)
    assert np.all(q.diameter_m >= 10.0)
    assert np.all(cat.a_m >= cat.b_m) and np.allclose(2 * np.sqrt(cat.a_m * cat.b_m), cat.diameter_m)
    assert np.all(cat.a_m / cat.b_m <= 1.1 + 1e-9)


def test_orbital_scenes_have_complex_craters():
    w = World({**FAST, "craters": {"surface_age_gyr": 3.9}}, 2)
    cat = w.catalog((0.2, 0.3), 300e3, min_diameter_m=15e3, visible_only=False)
    big = cat.subset(cat.diameter_m > 21e3)
    assert len(big) >= 3
    # complex: Pike's complex depth (shallower than a simple bowl would be), degraded a little
    want = 1044.0 * (big.diameter_m / 1000) ** 0.301
    assert np.all(big.depth_m <= 1.01 * want) and np.median(big.depth_m / want) > 0.6
    assert np.all(big.depth_m < 0.8 * 196.0 * (big.diameter_m / 1000) ** 1.01)


def test_patch_geometry_and_mesh(world, tmp_path):
    p = world.patch(CENTER, (100.0, 60.0), 2.0)
    assert isinstance(p, HeightPatch)
    assert p.heights.shape == (31, 51) and p.x_m[0] == -50 and p.y_m[-1] == 30
    want = latlon_to_pf(*CENTER, 0.0, radius_m=world.radius_m)
    assert np.allclose(p.site.origin_pf, want)
    m = p.to_mesh()
    assert isinstance(m, Mesh) and m.faces.dtype == np.int32 and m.vertex_normals.dtype == np.float32
    v = m.vertices[m.faces]
    n = np.cross(v[:, 1] - v[:, 0], v[:, 2] - v[:, 0])
    assert np.all(n[:, 2] > 0)  # CCW seen from above
    assert np.all(m.vertex_normals[:, 2] > 0)
    tm = m.to_trimesh()
    assert tm.vertices.shape == m.vertices.shape
    for ext in ("ply", "obj"):
        assert m.write(tmp_path / f"p.{ext}").stat().st_size > 0
    # curvature: a flat (no relief, no craters) patch drops by r^2 / 2R at the corners
    flat = World({"relief": {"enabled": False}, "craters": {"enabled": False}, "boulders": {"enabled": False}}, 0)
    q = flat.patch(CENTER, 20000.0, 1000.0)
    R = flat.radius_m
    assert q.heights[0, 0] == pytest.approx(np.sqrt(R**2 - 2 * 1e4**2) - R, abs=1e-3)


@pytest.mark.parametrize(
    "tree,match",
    [
        ({"craters": {"d_min_m": -1.0}}, "d_min_m"),
        ({"craters": {"d_min_m": 100.0, "d_max_m": 10.0}}, "must be smaller than d_max_m"),
        ({"craters": {"sfd": "hartmann"}}, "sfd"),
        ({"relief": {"hurst": 1.5}}, "hurst"),
    ],
)
def test_bad_configs_fail_before_work(tree, match):
    with pytest.raises(ConfigError, match=match):
        World(tree, 0)


def test_bad_patch_requests(world):
    with pytest.raises(InputError, match="resolution_m"):
        world.patch(CENTER, 100.0, 0.0)
    with pytest.raises(InputError, match="resolution_m"):
        world.patch(CENTER, 100.0, -2.0)
    with pytest.raises(InputError, match="extent_m"):
        world.patch(CENTER, -5.0, 1.0)
    with pytest.raises(InputError, match=r"GiB.*limit"):
        world.patch(CENTER, 1.0e6, 0.01)  # 1e8 x 1e8 nodes
    w = World({"max_patch_memory_gb": 0.5}, 0)
    assert w.estimate_patch_bytes(4096, 1.0) > 0.5 * 2**30
    with pytest.raises(LunarsimError, match="needs about"):
        w.patch(CENTER, 4096.0, 1.0)
