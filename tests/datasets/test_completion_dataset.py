"""Completion is one atomic step, and everything that can be refused is refused before the
first byte is written (issue 12, items 3 and 4)."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import generate, sequence, verify, writer  # noqa: E402
from lunarsim.datasets import manifest as mf  # noqa: E402
from lunarsim.datasets import open as open_dataset  # noqa: E402
from lunarsim.datasets.atomic import WriteFence  # noqa: E402
from lunarsim.errors import ConfigError, InputError, OutputError  # noqa: E402


class Killed(BaseException):
    """Stands for SIGKILL: nothing after it runs (no except Exception handler catches it)."""


def _kill(*a, **k):
    raise Killed


@pytest.fixture()
def scenario(monkeypatch):
    monkeypatch.setenv("LUNARSIM_SYNTH_FRAMES", "6")
    return load_scenario(None, ["seed=8", "output.layers=[range]"])


def _gen(scenario, d, **kw):
    kw.setdefault("producer", synth.SPEC)
    return generate(scenario, d, workers=1, progress=False, fsync=False, **kw)


def _kill_at(point: str, monkeypatch) -> None:
    if point == "retiring the writers":
        monkeypatch.setattr(WriteFence, "retire", _kill)
    elif point == "removing the work folder":
        monkeypatch.setattr(writer, "_remove_work_dir", _kill)
    elif point == "writing the final manifest":
        real = mf.write

        def write(path, m, **kw):
            if m.get("status") == "complete":
                raise Killed
            return real(path, m, **kw)

        monkeypatch.setattr(mf, "write", write)


@pytest.mark.parametrize("point", ["retiring the writers", "removing the work folder",
                                   "writing the final manifest"])
def test_a_kill_during_completion_leaves_a_resumable_dataset_not_a_rejected_one(
        tmp_path, scenario, monkeypatch, point):
    ref = tmp_path / "ref"
    _gen(scenario, ref)
    d = tmp_path / "ds"
    with monkeypatch.context() as mp:
        _kill_at(point, mp)
        with pytest.raises(Killed):
            _gen(scenario, d)
    m = mf.read(d)
    rep = verify(d)
    # never 'complete' with a problem: either not complete (and resumable) or clean
    assert m["status"] == "incomplete" and not rep.ok and rep.incomplete
    assert rep.missing == rep.corrupt == []
    with pytest.raises(InputError, match="incomplete"):
        open_dataset(d)
    with pytest.raises(OutputError, match="unfinished dataset"):
        _gen(scenario, d)
    res = _gen(scenario, d, resume=True)
    assert res.complete and res.produced == 0  # finished from the manifest, nothing redone
    assert synth.tree_digest(d) == synth.tree_digest(ref) and verify(d).ok


def test_staged_manifest_with_a_missing_file_is_redone_not_committed(tmp_path, scenario, monkeypatch):
    ref = tmp_path / "ref"
    _gen(scenario, ref)
    d = tmp_path / "ds"
    with monkeypatch.context() as mp:
        mp.setattr(writer, "_remove_work_dir", _kill)
        with pytest.raises(Killed):
            _gen(scenario, d)
    (d / "frames" / "000004.png").unlink()
    res = _gen(scenario, d, resume=True)
    assert res.complete and res.produced >= 1
    assert synth.tree_digest(d) == synth.tree_digest(ref) and verify(d).ok


# --------------------------------------------------------------------------- before writing


UNDERGROUND = "".join(f"start 0 {10 * k} -50 0 -90 0\n" for k in range(6))


@pytest.fixture()
def underground(tmp_path):
    (tmp_path / "under.fli").write_text(UNDERGROUND)
    cfg = tmp_path / "under.yaml"
    cfg.write_text("seed: 1\ncamera: {width_px: 32, height_px: 32}\nrender: {spp: 1}\n"
                   "trajectory:\n  motion: {kind: pangu_flight, file: under.fli}\n")
    return cfg


def test_underground_flight_file_is_refused_before_writing(tmp_path, underground, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # the flight file is relative to the working directory
    d = tmp_path / "out"
    assert main(["generate", str(underground), "-o", str(d), "-q"]) == 2
    err = capsys.readouterr().err
    assert "trajectory.motion.file = 'under.fli'" in err and "50 m below the terrain" in err
    assert "frame 0" in err and "Traceback" not in err and err.count("\n") == 1
    assert not d.exists()


@pytest.mark.parametrize("override", ["trajectory.sensors.star_tracker.boresight_body=[0, 0, 0]",
                                      "camera.distortion.k1=.nan"])
def test_bad_scenarios_write_nothing(tmp_path, capsys, override):
    d = tmp_path / "out"
    cfg = tmp_path / "s.yaml"
    cfg.write_text("seed: 1\n")
    assert main(["generate", str(cfg), "-o", str(d), "--producer", synth.SPEC, "--set", override]) == 2
    err = capsys.readouterr().err
    assert override.split("=")[0] in err and "Traceback" not in err and not d.exists()


def test_image_too_large_for_memory_is_refused_before_writing(tmp_path, capsys):
    d = tmp_path / "out"
    cfg = tmp_path / "huge.yaml"
    cfg.write_text("camera: {width_px: 32768, height_px: 32768}\n")
    assert main(["generate", str(cfg), "-o", str(d), "-q"]) == 2
    err = capsys.readouterr().err
    assert "camera.width_px x camera.height_px = 32768 x 32768" in err and "GiB" in err
    assert "Traceback" not in err and not d.exists()


def test_memory_check_uses_the_available_memory(monkeypatch):
    s = load_scenario(None, ["camera.width_px=2048", "camera.height_px=2048"])
    monkeypatch.setattr(sequence, "available_memory_bytes", lambda: 1 << 30)
    with pytest.raises(ConfigError, match=r"needs about 2\.1 GiB .* has 1\.0 GiB available"):
        sequence.SequenceProducer().check(s)
    monkeypatch.setattr(sequence, "available_memory_bytes", lambda: 8 << 30)
    sequence.SequenceProducer().check(s)


def test_force_with_a_bad_scenario_keeps_the_old_dataset(tmp_path, scenario, underground, monkeypatch):
    d = tmp_path / "ds"
    _gen(scenario, d)
    before = synth.tree_digest(d)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="below the terrain"):
        generate(load_scenario(underground), d, force=True, workers=1, progress=False)
    assert synth.tree_digest(d) == before and verify(d).ok


class NoPlan(synth.SynthProducer):
    """A producer whose plan must not be built."""

    def n_frames(self, scenario):
        raise AssertionError("the frame plan was built")


def test_finished_dataset_is_refused_before_the_plan(tmp_path, scenario, monkeypatch):
    d = tmp_path / "ds"
    _gen(scenario, d)
    before = synth.tree_digest(d)
    monkeypatch.setattr(synth.SynthProducer, "n_frames", NoPlan.n_frames)
    with pytest.raises(OutputError, match="finished dataset"):
        _gen(scenario, d)
    assert _gen(scenario, d, resume=True).produced == 0  # resuming a finished one: no plan either
    with pytest.raises(OutputError, match="different scenario"):
        _gen(load_scenario(None, ["seed=9", "output.layers=[range]"]), d, resume=True)
    assert synth.tree_digest(d) == before


def test_dataset_held_by_another_run_is_refused_before_the_plan(tmp_path, scenario, monkeypatch):
    from lunarsim.datasets.atomic import DirLock

    d = tmp_path / "ds"
    _gen(scenario, d)
    monkeypatch.setattr(synth.SynthProducer, "n_frames", NoPlan.n_frames)
    with DirLock(d):
        for kw in ({"force": True}, {"resume": True}):
            with pytest.raises(OutputError, match="another lunarsim process is writing"):
                _gen(scenario, d, **kw)
