"""lunarsim.terrain: a deterministic procedural Moon (relief, craters, catalog, patches, meshes)."""

from .catalog import CraterCatalog
from .clipmap import Clipmap, build_clipmap
from .config import TerrainConfig
from .patch import HeightPatch, Mesh
from .world import World

__all__ = ["Clipmap", "CraterCatalog", "build_clipmap", "HeightPatch", "Mesh", "TerrainConfig", "World"]
