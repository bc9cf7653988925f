"""A clipmap's albedo map is band-limited at each level's own cell (issue 11 item 7)."""

from __future__ import annotations

import numpy as np

from lunarsim.frames import SiteFrame
from lunarsim.render import photometry
from lunarsim.render.albedo import vertex_albedo
from lunarsim.render.config import RenderConfig
from lunarsim.render.renderer import _bsdf_for
from lunarsim.render.scene import TerrainMesh
from lunarsim.terrain import CraterCatalog, HeightPatch
from lunarsim.terrain.clipmap import build_windowed


class _FlatWorld:
    def patch(self, center, extent, res, offset_m=(0.0, 0.0)):
        ex, ey = np.broadcast_to(np.asarray(extent, dtype=float), (2,))
        nx, ny = round(ex / res) + 1, round(ey / res) + 1
        x = offset_m[0] + (np.arange(nx) - (nx - 1) / 2) * res
        y = offset_m[1] + (np.arange(ny) - (ny - 1) / 2) * res
        return HeightPatch(np.zeros((ny, nx), np.float32), x, y, res, SiteFrame.at_latlon(0.3, 0.4),
                           np.zeros(0, np.int64), catalog=CraterCatalog.empty(), albedo=np.ones((ny, nx), np.float32))


def test_clipmap_vertex_albedo_is_band_limited_per_level():
    # A detail texture with octaves from 40 m down: the 2 m level keeps the fine ones, the
    # 16 m level only those of at least 32 m (sampled at 16 m the finer ones would alias).
    clip = build_windowed(_FlatWorld(), (0.3, 0.4), 2.0, [(-8, 8, -8, 8), (-8, 8, -8, 8), (-8, 8, -8, 8),
                                                            (-8, 8, -8, 8)])
    mesh = TerrainMesh.from_patch(clip)
    cfg = RenderConfig.model_validate({"photometry": {"albedo_map": {"detail_amplitude": 0.3, "detail_size_m": 40.0}}})
    _, attrs = _bsdf_for(cfg, mesh, seed=7)
    got = attrs[photometry.VERTEX_ALBEDO]
    amap = cfg.photometry.albedo_map
    for r in (2.0, 16.0):
        at = mesh.vertex_resolution_m == r
        want = vertex_albedo(mesh.vertices_site[at], mesh.site, seed=7, config=amap, resolution_m=r)
        np.testing.assert_allclose(got[at], want, rtol=1e-5)
    coarse = mesh.vertex_resolution_m == 16.0
    fine_limit = vertex_albedo(mesh.vertices_site[coarse], mesh.site, seed=7, config=amap, resolution_m=2.0)
    assert np.max(np.abs(fine_limit - got[coarse])) > 1e-3  # the fine octaves are left out there
