"""Height patches on a local site (ENU) grid and their triangle meshes."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from lunarsim.errors import InputError, OutputError
from lunarsim.frames import SiteFrame


@dataclass(frozen=True)
class Mesh:
    """A triangle mesh in a site frame.

    Attributes
    ----------
    vertices : (N, 3) float64
        Site-frame positions [m].
    faces : (M, 3) int32
        Vertex indices, counter-clockwise seen from above (normals point up).
    vertex_normals : (N, 3) float32
        Unit normals.
    """

    vertices: NDArray[np.float64]
    faces: NDArray[np.int32]
    vertex_normals: NDArray[np.float32]

    def to_trimesh(self):
        """A ``trimesh.Trimesh`` sharing these arrays (no processing / merging)."""
        import trimesh

        return trimesh.Trimesh(vertices=self.vertices, faces=self.faces,
                               vertex_normals=self.vertex_normals, process=False)

    def write(self, path: str | Path) -> Path:
        """Write the mesh as .ply (binary) or .obj."""
        p = Path(path)
        ext = p.suffix.lower()
        if ext not in (".ply", ".obj"):
            raise InputError(f"mesh path = {str(p)!r}: expected a .ply or .obj file name")
        try:
            data = self.to_trimesh().export(file_type=ext[1:])
            tmp = p.with_name(p.name + ".tmp")
            tmp.write_bytes(data if isinstance(data, bytes) else data.encode())
            tmp.replace(p)
        except OSError as e:
            raise OutputError(f"{p}: cannot write mesh ({e})") from None
        return p


@dataclass(frozen=True)
class HeightPatch:
    """Terrain heights on a regular grid of a local site (ENU) frame.

    Attributes
    ----------
    heights : (ny, nx) float32
        Height [m] along the site up axis (z) of the surface at node (x_m[j], y_m[i]),
        including the curvature drop of the sphere.
    x_m : (nx,) float64
        East coordinates of the nodes in the site frame [m], ascending.
    y_m : (ny,) float64
        North coordinates of the nodes [m], ascending.
    resolution_m : float
        Node spacing [m].
    site : SiteFrame
        Site origin on the reference sphere at the patch centre, ENU axes.
    crater_ids : (k,) int64
        Ids of the catalog craters stamped in the patch.
    lod : dict
        Level of detail: ``min_crater_diameter_m``, ``min_relief_wavelength_m``,
        ``min_boulder_diameter_m``, ``smoothing_sigma_m``, counts.
    catalog : CraterCatalog, optional
        The stamped craters as the patch shows them (``World.patch_catalog``).
    albedo : (ny, nx) float32, optional
        Albedo multiplier of the terrain's geology at the nodes (crater maturity,
        :mod:`lunarsim.terrain.maturity`); None: uniform.
    """

    heights: NDArray[np.float32]
    x_m: NDArray[np.float64]
    y_m: NDArray[np.float64]
    resolution_m: float
    site: SiteFrame
    crater_ids: NDArray[np.int64]
    lod: dict[str, Any] = field(default_factory=dict)
    catalog: Any = field(default=None, repr=False, compare=False)
    albedo: NDArray[np.float32] | None = field(default=None, repr=False, compare=False)

    @property
    def shape(self) -> tuple[int, int]:
        return self.heights.shape

    def points_site(self) -> NDArray[np.float64]:
        """(ny, nx, 3) site-frame positions of the surface nodes [m]."""
        xx, yy = np.meshgrid(self.x_m, self.y_m)
        return np.stack([xx, yy, self.heights.astype(np.float64)], axis=-1)

    def to_mesh(self) -> Mesh:
        """Triangulate the grid (two triangles per cell, CCW seen from above)."""
        ny, nx = self.heights.shape
        v = self.points_site().reshape(-1, 3)
        k = (np.arange(ny - 1)[:, None] * nx + np.arange(nx - 1)[None, :]).ravel().astype(np.int64)
        f1 = np.stack([k, k + 1, k + nx], axis=1)
        f2 = np.stack([k + 1, k + nx + 1, k + nx], axis=1)
        faces = np.concatenate([f1, f2]).astype(np.int32)
        h = self.heights.astype(np.float64)
        gy, gx = np.gradient(h, self.y_m, self.x_m)
        n = np.stack([-gx, -gy, np.ones_like(h)], axis=-1)
        n /= np.linalg.norm(n, axis=-1, keepdims=True)
        return Mesh(vertices=v, faces=faces, vertex_normals=n.reshape(-1, 3).astype(np.float32))
