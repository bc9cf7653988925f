"""The producer's TerrainCache: datasets that differ only in the Sun share their world, patch,
mesh and Mitsuba scene, and a frame made through the cache has the bytes of a fresh one."""

from __future__ import annotations

import hashlib

import pytest

from lunarsim.config import load_scenario
from lunarsim.datasets.cache import TerrainCache
from lunarsim.datasets.demo import DEMO_SCENARIO
from lunarsim.datasets.producer import DEFAULT_PRODUCER, load_producer
from lunarsim.datasets.writer import generate

TINY = [
    "camera.width_px=32", "camera.height_px=32", "render.spp=1", "trajectory.images.count=1",
    "trajectory.images.start_s=710", "output.patches.max_cells=65", "terrain.craters.d_min_m=20",
    "trajectory.sensors.imu.rate_hz=100", "output.layers=[radiance,range,incidence,shadow,crater_id]",
]  # fmt: skip
#: Sun elevations [deg] in the order rendered: the shared scene is re-lit twice.
ELEVATIONS = (35.0, 90.0, 10.0)


def _hashes(root):
    return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}  # fmt: skip


@pytest.fixture
def producer():
    """The process' default producer (the one ``generate`` uses) with its cache restored after."""
    prod = load_producer(DEFAULT_PRODUCER)
    kept = prod.cache
    yield prod
    prod.cache = kept


def _sweep(producer, cache, root, sets=()):
    producer.cache = cache
    out = {}
    for el in ELEVATIONS:
        sc = load_scenario(DEMO_SCENARIO, [*TINY, *sets, f"illumination.sun_elevation_deg={el}"])
        generate(sc, root / f"el{el:g}", workers=1, progress=False, fsync=False)
        out[el] = _hashes(root / f"el{el:g}")
    return out


def test_shared_terrain_gives_the_bytes_of_fresh_builds(producer, tmp_path):
    shared = TerrainCache()
    cached = _sweep(producer, shared, tmp_path / "cached")
    # one world / patch / scene / sensor table set for the three Suns, re-lit twice
    assert shared.builds == {"plan": 1, "static": 1, "renderer": 1}, shared
    assert shared.hits["renderer"] == 2 and shared.hits["static"] == 2 and shared.hits["plan"] >= 2
    fresh_cache = TerrainCache(0)
    fresh = _sweep(producer, fresh_cache, tmp_path / "fresh")
    assert fresh_cache.builds["renderer"] == 3 and not fresh_cache.hits
    for el in ELEVATIONS:
        assert cached[el] == fresh[el], el
    # the re-lit frames really are lit by their own Sun
    img = "frames/000000.png"
    assert len({cached[el][img] for el in ELEVATIONS}) == 3
    assert len({cached[el]["layers/000000_radiance.exr"] for el in ELEVATIONS}) == 3


def test_sensor_electronics_share_the_terrain_and_keep_the_bytes(producer, tmp_path):
    noise = ("camera.sensor.read_noise_e=5", "camera.sensor.read_noise_e=300")

    def run(cache, root):
        producer.cache = cache
        out = {}
        for s in noise:
            sc = load_scenario(DEMO_SCENARIO, [*TINY, s, "camera.sensor.exposure_mode=fixed"])
            generate(sc, root / s, workers=1, progress=False, fsync=False)
            out[s] = _hashes(root / s)
        return out

    shared = TerrainCache()
    cached = run(shared, tmp_path / "cached")
    assert shared.builds == {"plan": 1, "static": 1, "renderer": 1}, shared
    fresh = run(TerrainCache(0), tmp_path / "fresh")
    assert cached == fresh
    assert cached[noise[0]]["frames/000000.png"] != cached[noise[1]]["frames/000000.png"]


def test_point_sun_is_not_relit_in_place(producer, tmp_path):
    shared = TerrainCache()
    _sweep(producer, shared, tmp_path, ["illumination.sun_model=point"])
    assert shared.builds["plan"] == 1 and shared.builds["static"] == 1
    assert shared.builds["renderer"] == 3  # Mitsuba's directional Sun cannot move: a scene per Sun


def test_cache_is_a_bounded_lru():
    c = TerrainCache(maxsize=2)
    calls = []

    def build(v):
        return lambda: calls.append(v) or v

    assert [c.get("k", i, build(i)) for i in (1, 2, 1, 3, 2)] == [1, 2, 1, 3, 2]
    assert calls == [1, 2, 3, 2]  # 2 was dropped when 3 came (1 had been used since)
    assert c.builds == {"k": 4} and c.hits == {"k": 1} and len(c) == 2
    none = TerrainCache(0)
    assert [none.get("k", 1, build(1)) for _ in range(2)] == [1, 1] and none.builds == {"k": 2}
    with pytest.raises(ValueError, match="maxsize"):
        TerrainCache(-1)
