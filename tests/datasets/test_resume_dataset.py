"""Resume: after kill -9 of the whole run, a killed worker or a full disk, ``--resume``
finishes the dataset with exactly the bytes of an uninterrupted run."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import GenerationError, generate, verify  # noqa: E402
from lunarsim.datasets import open as open_dataset  # noqa: E402
from lunarsim.datasets.atomic import TEMP_MARK  # noqa: E402
from lunarsim.errors import InputError, OutputError  # noqa: E402

YAML = "seed: 11\nname: resume\noutput:\n  layers: [range, normal]\n"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the scenario in YAML."""
    return synth.reference_run(tmp_path_factory.mktemp("ref"), YAML)


def _markers(d: Path) -> set[int]:
    return {int(p.stem) for p in (d / ".lunarsim" / "done").glob("0*.json")}


def _kill_mid_run(cfg: Path, d: Path, workers: int, after: int) -> set[int]:
    env = synth.subprocess_env(LUNARSIM_SYNTH_SLEEP="0.25")
    cmd = [sys.executable, "-m", "lunarsim.cli", "generate", str(cfg), "-o", str(d),
           "--producer", synth.SPEC, "--workers", str(workers), "-q"]
    proc = subprocess.Popen(cmd, env=env, start_new_session=True,
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 60
    try:
        while len(_markers(d)) < after if d.exists() else True:
            if proc.poll() is not None:
                raise AssertionError(f"generate ended early: {proc.stderr.read().decode()}")
            if time.monotonic() > deadline:
                raise AssertionError("generate made no progress")
            time.sleep(0.02)
    finally:
        os.killpg(proc.pid, signal.SIGKILL)  # the whole run: CLI and its workers
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    return _markers(d)


@pytest.mark.parametrize("workers", [1, 2])
def test_resume_after_kill_9_of_the_whole_run(tmp_path, reference, workers):
    cfg, ref = reference
    d = tmp_path / "ds"
    done = _kill_mid_run(cfg, d, workers, after=2)
    assert 2 <= len(done) < 8
    with pytest.raises(InputError, match="incomplete"):
        open_dataset(d)
    assert not verify(d).ok
    # what a kill mid-frame can leave behind, made explicit: a temp file, and files of an
    # unfinished frame (no done marker), one of them garbage
    pending = max(set(range(8)) - done)
    (d / "frames" / f".{pending:06d}.png{TEMP_MARK}4242-dead").write_bytes(b"partial")
    (d / "layers").mkdir(exist_ok=True)
    (d / "frames" / f"{pending:06d}.png").write_bytes(b"\x89PNG truncated")
    # and a done frame whose file was damaged afterwards: redone, not trusted
    victim = min(done)
    (d / "labels" / f"{victim:06d}.csv").write_bytes(b"crater_id\n")
    res = generate(load_scenario(cfg), d, resume=True, workers=1, progress=False, fsync=False)
    assert res.complete and res.reused == len(done) - 1 and res.produced == 8 - res.reused
    assert synth.tree_digest(d) == ref
    assert verify(d).ok


def test_resume_after_a_killed_worker(tmp_path, reference, monkeypatch):
    cfg, ref = reference
    d = tmp_path / "ds"
    monkeypatch.setenv("PYTHONPATH", str(synth.SUPPORT_DIR))
    monkeypatch.setenv("LUNARSIM_SYNTH_DIE_AT", "5")
    with pytest.raises(GenerationError, match=r"worker process died.*--resume"):
        generate(load_scenario(cfg), d, producer=synth.SPEC, workers=2, progress=False, fsync=False)
    assert 5 not in _markers(d)
    assert not any(TEMP_MARK in p.name for p in d.rglob("*"))
    m = json.loads((d / "manifest.json").read_text())
    assert m["status"] == "incomplete"
    assert {e["index"] for e in m["frames"] if e["status"] == "done"} == _markers(d)
    monkeypatch.delenv("LUNARSIM_SYNTH_DIE_AT")
    res = generate(load_scenario(cfg), d, resume=True, workers=1, progress=False, fsync=False)
    assert res.complete and res.produced == 8 - res.reused and res.produced >= 1
    assert synth.tree_digest(d) == ref


def _partial(cfg: Path, d: Path, monkeypatch, stop_after: int = 3) -> None:
    """An interrupted in-process run (Ctrl-C after a few frames)."""
    from lunarsim.datasets import writer

    real = writer.write_frame
    count = {"n": 0}

    def interrupted(*a, **k):
        if count["n"] >= stop_after:
            raise KeyboardInterrupt
        count["n"] += 1
        return real(*a, **k)

    monkeypatch.setattr(writer, "write_frame", interrupted)
    with pytest.raises(KeyboardInterrupt):
        generate(load_scenario(cfg), d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    monkeypatch.setattr(writer, "write_frame", real)


def test_resume_from_the_cli_without_config(tmp_path, reference, monkeypatch, capsys):
    cfg, ref = reference
    d = tmp_path / "ds"
    _partial(cfg, d, monkeypatch)
    assert _markers(d) == {0, 1, 2}
    assert main(["generate", "-o", str(d), "--resume", "--workers", "1", "-q"]) == 0
    assert "3 kept from an earlier run" in capsys.readouterr().out
    assert synth.tree_digest(d) == ref
    # resuming a finished dataset is a no-op
    assert main(["generate", str(cfg), "-o", str(d), "--resume", "--producer", synth.SPEC, "-q"]) == 0
    assert synth.tree_digest(d) == ref


def test_resume_with_another_scenario_is_refused(tmp_path, reference, monkeypatch):
    cfg, _ = reference
    d = tmp_path / "ds"
    _partial(cfg, d, monkeypatch)
    before = synth.tree_digest(d)
    other = load_scenario(cfg, ["seed=12"])
    with pytest.raises(OutputError, match=r"different scenario \(seed: 11 in the dataset, 12 now\)"):
        generate(other, d, resume=True, producer=synth.SPEC, workers=1, progress=False)
    with pytest.raises(OutputError, match=r"frames 0:8 of 8 \(now 2:4 of 8\)"):
        generate(load_scenario(cfg), d, resume=True, frames=(2, 4), producer=synth.SPEC, workers=1)
    with pytest.raises(OutputError, match="producer"):
        generate(load_scenario(cfg), d, resume=True, producer="lunarsim_synth:ChunkedSynthProducer",
                 workers=1, progress=False)
    assert synth.tree_digest(d) == before


def test_resume_refuses_changed_package_versions(tmp_path, reference, monkeypatch):
    from lunarsim.datasets import manifest as mf

    cfg, _ = reference
    d = tmp_path / "ds"
    _partial(cfg, d, monkeypatch)
    real = mf.package_versions
    monkeypatch.setattr(mf, "package_versions", lambda: {**real(), "numpy": "0.0.1"})
    with pytest.raises(OutputError, match=r"package versions \(numpy .* -> 0.0.1\)"):
        generate(load_scenario(cfg), d, resume=True, workers=1, progress=False)


def test_second_writer_is_locked_out(tmp_path, reference):
    from lunarsim.datasets.atomic import DirLock

    cfg, _ = reference
    d = tmp_path / "ds"
    (d / ".lunarsim").mkdir(parents=True)
    with DirLock(d), pytest.raises(OutputError, match="another lunarsim process"):
        generate(load_scenario(cfg), d, producer=synth.SPEC, workers=1, progress=False)
