"""A deterministic synthetic frame producer for the dataset-infrastructure tests.

Importable in fresh processes (spawned pool workers, Dask workers, ``python -m
lunarsim.cli`` subprocesses) when this directory is on ``PYTHONPATH``; use it as
``--producer lunarsim_synth:SynthProducer``.

Every byte comes from ``rng_for(scenario.seed, "render.mitsuba", index)``, so frame k is a
pure function of (scenario, k). Environment knobs (read at call time):

- ``LUNARSIM_SYNTH_FRAMES``: sequence length (default 8);
- ``LUNARSIM_SYNTH_SHAPE``: image size ``HxW`` (default 12x16);
- ``LUNARSIM_SYNTH_SLEEP``: seconds to sleep in each ``produce`` (to kill a run mid-way);
- ``LUNARSIM_SYNTH_DIE_AT``: frame index at which the producing process dies (``os._exit``),
  simulating a killed worker;
- ``LUNARSIM_SYNTH_SIGINT_AT``: frame index at which the producing process sends SIGINT to
  its whole process group, as a terminal does on Ctrl-C (the other worker may still be
  starting up then).
"""

from __future__ import annotations

import hashlib
import os
import signal
import time
from pathlib import Path

import numpy as np

from lunarsim.datasets.producer import FrameOutput
from lunarsim.rng import int_seed, rng_for

SUPPORT_DIR = Path(__file__).resolve().parent
SPEC = "lunarsim_synth:SynthProducer"
SHAPE = (12, 16)  # (H, W): tiny images keep the tests fast


class SynthProducer:
    """Images, layers, labels, records and static tables from the scenario's seed."""

    version = "synth-1"
    uses_renderer = False

    def n_frames(self, scenario) -> int:
        return int(os.environ.get("LUNARSIM_SYNTH_FRAMES", "8"))

    def prepare(self, scenario):
        shape = os.environ.get("LUNARSIM_SYNTH_SHAPE")
        hw = tuple(int(v) for v in shape.split("x")) if shape else SHAPE
        return {"shape": hw, "prepared_in": os.getpid()}

    def produce(self, context, scenario, index: int) -> FrameOutput:
        sleep = float(os.environ.get("LUNARSIM_SYNTH_SLEEP", "0") or 0)
        if sleep:
            time.sleep(sleep)
        die = os.environ.get("LUNARSIM_SYNTH_DIE_AT")
        if die is not None and int(die) == index:
            os._exit(17)
        sigint = os.environ.get("LUNARSIM_SYNTH_SIGINT_AT")
        if sigint is not None and int(sigint) == index:
            os.killpg(os.getpgrp(), signal.SIGINT)
        h, w = context["shape"]
        rng = rng_for(scenario.seed, "render.mitsuba", index)
        image = rng.integers(0, 4096, size=(h, w), dtype=np.uint16)
        layers = {}
        for name in scenario.output.layers:
            if name == "normal":
                layers[name] = rng.random((h, w, 3), dtype=np.float32)
            elif name == "crater_id":
                layers[name] = rng.integers(0, 100, size=(h, w)).astype(np.uint32)
            else:
                layers[name] = rng.random((h, w), dtype=np.float32) * np.float32(1000.0)
        k = int(rng.integers(0, 4))
        a = rng.uniform(2.0, 6.0, k)
        labels = {
            "crater_id": rng.integers(0, 10_000, k).astype(np.int64),
            "u_px": rng.uniform(0, w, k),
            "v_px": rng.uniform(0, h, k),
            "a_px": a,
            "b_px": a * rng.uniform(0.5, 1.0, k),
            "angle_rad": rng.uniform(0, np.pi, k),
            "visible": rng.random(k) < 0.5,
        }
        record = {
            "t_s": 0.5 * index + 1.0 / 3.0,
            "exposure_s": float(rng.uniform(1e-3, 5e-3)),
            "position_pf_m": rng.normal(0.0, 1.0e6, 3),
            "q_pf_from_cam": rng.normal(0.0, 1.0, 4) / 2.0,
            "patch_id": f"p{index // 3}",
            "patch_resolution_m": 2.0 ** -(index // 3),
            "altitude_m": np.float32(1000.0 - index),
            "lit": bool(index % 2),
        }
        return FrameOutput(
            image=image,
            layers=layers,
            tables={"labels": labels},
            record=record,
            seeds={"render.mitsuba": int_seed(scenario.seed, "render.mitsuba", index)},
        )

    def produce_static(self, scenario):
        rng = rng_for(scenario.seed, "terrain.craters", 0)
        n = 5
        catalog = {
            "id": np.arange(n, dtype=np.int64),
            "lat_rad": rng.uniform(-0.1, 0.1, n),
            "lon_rad": rng.uniform(-0.1, 0.1, n),
            "center_pf": rng.normal(0.0, 1.7e6, (n, 3)),
            "diameter_m": rng.uniform(10.0, 500.0, n),
        }
        t = np.arange(20) / 100.0
        imu = {"t_s": t, "gyro_rad_s": rng.normal(0.0, 1e-4, (20, 3)), "accel_m_s2": rng.normal(0.0, 1e-3, (20, 3))}
        return {"catalog": catalog, "imu": imu}


def tree_digest(root: str | os.PathLike) -> dict[str, str]:
    """Relative path -> SHA-256 of every file below ``root`` (to compare two datasets)."""
    root = Path(root)
    return {
        p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


def reference_run(base: Path, yaml_text: str) -> tuple[Path, dict[str, str]]:
    """Write ``yaml_text`` to ``base/scenario.yaml`` and generate it uninterrupted (1 worker)
    into ``base/ref``; return the config path and the digest of the dataset."""
    from lunarsim.config import load_scenario
    from lunarsim.datasets import generate

    cfg = Path(base) / "scenario.yaml"
    cfg.write_text(yaml_text)
    d = Path(base) / "ref"
    generate(load_scenario(cfg), d, producer=SPEC, workers=1, progress=False, fsync=False)
    return cfg, tree_digest(d)


def subprocess_env(**extra: str) -> dict[str, str]:
    """Environment for a child process that must import this module."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(SUPPORT_DIR), env.get("PYTHONPATH")]))
    env.update(extra)
    return env


class ChunkedSynthProducer(SynthProducer):
    """The same frames, in tasks of 3 consecutive frames (bytes must not change)."""

    chunk_frames = 3


class BadImageProducer(SynthProducer):
    """Returns a float image for frame 2 (the writer must name the frame and the problem)."""

    def produce(self, context, scenario, index: int) -> FrameOutput:
        out = super().produce(context, scenario, index)
        if index == 2:
            out.image = out.image.astype(np.float64)
        return out
