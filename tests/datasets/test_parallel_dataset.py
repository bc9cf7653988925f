"""Determinism at scale: bytes do not depend on the worker count, the task size, the
completion order or the executor (process pool vs Dask)."""

from __future__ import annotations

import random
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import generate, parallel, writer  # noqa: E402
from lunarsim.datasets import manifest as mf  # noqa: E402
from lunarsim.errors import ConfigError  # noqa: E402

SETS = ["seed=21", "output.layers=[range,crater_id]"]


@pytest.fixture(scope="module")
def serial(tmp_path_factory):
    d = tmp_path_factory.mktemp("par") / "serial"
    generate(load_scenario(None, SETS), d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    return synth.tree_digest(d)


@pytest.fixture(autouse=True)
def _importable_in_workers(monkeypatch):
    monkeypatch.setenv("PYTHONPATH", str(synth.SUPPORT_DIR))
    monkeypatch.setenv("LUNARSIM_SYNTH_FRAMES", "8")


def test_one_vs_two_workers_identical_bytes(tmp_path, serial):
    generate(load_scenario(None, SETS), tmp_path / "two", producer=synth.SPEC, workers=2,
             progress=False, fsync=False)
    assert synth.tree_digest(tmp_path / "two") == serial
    # tasks of 3 frames instead of 1: same bytes (the producer name is part of the manifest,
    # so compare everything but the manifest, then the frame entries)
    generate(load_scenario(None, SETS), tmp_path / "chunk", producer="lunarsim_synth:ChunkedSynthProducer",
             workers=2, progress=False, fsync=False)
    chunked = synth.tree_digest(tmp_path / "chunk")
    assert {k: v for k, v in chunked.items() if k != "manifest.json"} == {
        k: v for k, v in serial.items() if k != "manifest.json"
    }


def test_manifest_does_not_depend_on_completion_order(tmp_path):
    scenario = load_scenario(None, SETS)
    d = tmp_path / "ds"
    generate(scenario, d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    m = mf.read(d)
    entries = {e["index"]: e for e in m["frames"]}
    head = {k: m[k] for k in mf.header(scenario, producer_name=synth.SPEC, producer_version="synth-1",
                                        start=0, stop=8, sequence_frames=8)}
    static = {"files": {k: v for k, v in m["files"].items() if k != "tables/poses.csv"},
              "tables": {k: v for k, v in m["tables"].items() if k not in ("poses", "labels")}}
    indices = list(range(8))
    texts = set()
    for seed in range(5):
        order = indices[:]
        random.Random(seed).shuffle(order)
        done = {i: {**entries[i], "tables": {"labels": {"columns": m["tables"]["labels"]["columns"]}}}
                for i in order}
        a = writer.assemble_manifest(head, indices, done, static, {"tables/poses.csv": m["files"]["tables/poses.csv"]},
                                     m["tables"]["poses"]["columns"])
        texts.add(mf.canonical_json(a))
    assert texts == {(d / "manifest.json").read_text()}


def test_tasks_carry_indices_not_arrays():
    scenario = load_scenario(None, SETS)
    tasks = parallel.make_tasks(Path("/x"), synth.SPEC, scenario, [0, 1, 2, 5, 6, 9], chunk=2,
                                threads=1, uses_renderer=False, fsync=True)
    assert [t.indices for t in tasks] == [(0, 1), (2,), (5, 6), (9,)]
    import pickle

    assert max(len(pickle.dumps(t)) for t in tasks) < 20_000


def test_worker_initialises_the_renderer_with_its_thread_count(tmp_path, monkeypatch):
    from lunarsim.render import backend

    calls = []
    monkeypatch.setattr(backend, "init", lambda variant=None, *, threads=None: calls.append(threads))
    monkeypatch.setattr(parallel, "_STATE", {})
    monkeypatch.setattr(synth.SynthProducer, "uses_renderer", True)
    generate(load_scenario(None, SETS), tmp_path / "ds", producer=synth.SPEC, workers=1, threads=3,
             progress=False, fsync=False)
    assert calls == [3]


def test_progress_bar_reports_rate(tmp_path, capsys):
    generate(load_scenario(None, SETS), tmp_path / "ds", producer=synth.SPEC, workers=1, progress=True, fsync=False)
    err = capsys.readouterr().err
    assert "8/8" in err and "frame/s" in err


def test_bad_parallel_arguments(tmp_path):
    sc = load_scenario(None, SETS)
    with pytest.raises(ConfigError, match="--workers = 0"):
        generate(sc, tmp_path / "a", producer=synth.SPEC, workers=0, progress=False)
    with pytest.raises(ConfigError, match="--scheduler = 'carrier-pigeon'"):
        generate(sc, tmp_path / "b", producer=synth.SPEC, scheduler="carrier-pigeon", progress=False)
    with pytest.raises(ConfigError, match="--frames = 9:12: selects no frame"):
        generate(sc, tmp_path / "c", producer=synth.SPEC, frames=(9, 12), progress=False)
    with pytest.raises(ConfigError, match=r"--frames = 6:100: stop 100 is outside the 8-frame sequence.*6:8"):
        generate(sc, tmp_path / "f", producer=synth.SPEC, frames=(6, 100), progress=False)
    with pytest.raises(ConfigError, match=r"--frames = -9:: start -9 is outside"):
        generate(sc, tmp_path / "g", producer=synth.SPEC, frames=(-9, None), progress=False)
    assert writer.resolve_selection((6, None), 8) == (6, 8)
    assert writer.resolve_selection((-2, 8), 8) == (6, 8)
    assert not any((tmp_path / n).exists() for n in "abcfg")  # refused before writing anything
    with pytest.raises(ConfigError, match="producer = 'nope'"):
        generate(sc, tmp_path / "d", producer="nope", progress=False)
    with pytest.raises(ConfigError, match="cannot import module 'no_such_mod'"):
        generate(sc, tmp_path / "e", producer="no_such_mod:X", progress=False)


def test_dask_cluster_equals_process_pool(tmp_path, serial):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=None, host="127.0.0.1") as cluster:
        generate(load_scenario(None, SETS), tmp_path / "dask", producer=synth.SPEC,
                 scheduler=cluster.scheduler_address, progress=False, fsync=False)
    assert synth.tree_digest(tmp_path / "dask") == serial


def test_dask_local_cluster_started_by_generate(tmp_path, serial):
    generate(load_scenario(None, SETS), tmp_path / "local", producer=synth.SPEC, scheduler="local",
             workers=2, progress=False, fsync=False)
    assert synth.tree_digest(tmp_path / "local") == serial
