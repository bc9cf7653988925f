"""No orphan writers, no Ctrl-C tracebacks (issue 12, items 1 and 2).

Workers die with the ``generate`` process (kill -9 of the parent alone, as ``kill PID`` or the
out-of-memory killer do), every rename into a dataset is fenced by the identity of the run
holding it, and Ctrl-C during a 2-worker run is one line, exit 130 and resumable."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import generate, parallel, verify, writer  # noqa: E402
from lunarsim.datasets.atomic import FencedOut, WriteFence, write_bytes  # noqa: E402

YAML = "seed: 13\nname: orphans\noutput:\n  layers: [range]\n"


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """An uninterrupted run of the scenario in YAML."""
    return synth.reference_run(tmp_path_factory.mktemp("orph"), YAML)


def _start(cfg: Path, d: Path, **env: str) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "lunarsim", "generate", str(cfg), "-o", str(d), "--producer",
           synth.SPEC, "--workers", "2", "-q", "--no-fsync"]
    return subprocess.Popen(cmd, env=synth.subprocess_env(**env), start_new_session=True,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _markers(d: Path) -> int:
    return len(list((d / ".lunarsim" / "done").glob("0*.json")))


def _wait_for(cond, proc: subprocess.Popen, what: str, timeout: float = 60.0) -> None:
    deadline = time.monotonic() + timeout
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"generate ended before {what}: {proc.stderr.read()}")
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out waiting for {what}")
        time.sleep(0.02)


def _live_children(pid: int) -> list[int]:
    """Processes whose parent is ``pid`` (zombies count as dead)."""
    out = []
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.append(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return False
    return fields[0] != "Z"


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
def test_kill_9_of_the_parent_alone_leaves_no_writer(tmp_path, reference):
    cfg, ref = reference
    d = tmp_path / "ds"
    proc = _start(cfg, d, LUNARSIM_SYNTH_SLEEP="0.3", LUNARSIM_SYNTH_FRAMES="8")
    kids: list[int] = []
    try:
        _wait_for(lambda: d.exists() and _markers(d) >= 1, proc, "the first frame")
        kids = _live_children(proc.pid)
        assert len(kids) >= 2  # the pool workers (and multiprocessing's resource tracker)
        os.kill(proc.pid, signal.SIGKILL)  # the parent only, not its process group
        proc.wait()
        deadline = time.monotonic() + 5.0
        while any(_alive(k) for k in kids) and time.monotonic() < deadline:
            time.sleep(0.05)
        assert [k for k in kids if _alive(k)] == []
        before = synth.tree_digest(d)
        time.sleep(1.0)  # (8 frames at 0.3 s on 2 orphans would be done by now)
        assert synth.tree_digest(d) == before
    finally:
        for k in kids:  # whatever survived a failing run of this test
            if _alive(k):
                os.kill(k, signal.SIGKILL)
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    res = generate(load_scenario(cfg), d, resume=True, workers=1, progress=False, fsync=False)
    assert res.complete and synth.tree_digest(d) == ref


def test_fence_refuses_a_writer_whose_run_was_taken_over(tmp_path):
    work = tmp_path / "ds" / ".lunarsim"
    old = WriteFence.take_over(work, fsync=False)
    write_bytes(tmp_path / "ds" / "a.bin", b"ok", fence=old)
    new = WriteFence.take_over(work, fsync=False)  # another run holds the dataset now
    with pytest.raises(FencedOut, match="no longer holds the dataset"):
        write_bytes(tmp_path / "ds" / "b.bin", b"stale", fence=old)
    assert not (tmp_path / "ds" / "b.bin").exists()
    assert sorted(p.name for p in (tmp_path / "ds").iterdir()) == [".lunarsim", "a.bin"]  # no temp file
    write_bytes(tmp_path / "ds" / "c.bin", b"ok", fence=new)
    new.retire()  # the dataset is finished: nobody may write any more
    with pytest.raises(FencedOut):
        write_bytes(tmp_path / "ds" / "d.bin", b"late", fence=new)


def test_fence_refuses_a_writer_whose_holder_died(tmp_path):
    work = tmp_path / "ds" / ".lunarsim"
    fence = WriteFence.take_over(work, fsync=False)
    dead = subprocess.Popen([sys.executable, "-c", "pass"])
    dead.wait()
    orphan = WriteFence(fence.work_dir, fence.token, dead.pid, fence.host)
    with pytest.raises(FencedOut, match=rf"pid {dead.pid}\) is gone"):
        orphan.check()
    fence.check()  # the live holder (this process) still may


def test_orphan_of_an_old_run_cannot_mix_frames_into_a_forced_new_dataset(tmp_path, reference, monkeypatch):
    """The issue's sequence: a run of scenario A loses its parent, ``--force`` starts scenario B
    in the same directory, and A's worker goes on with its next frame."""
    monkeypatch.setenv("LUNARSIM_SYNTH_FRAMES", "8")
    cfg, _ = reference
    d = tmp_path / "ds"
    a = load_scenario(cfg)
    fence_a = {}
    real = writer.write_frame

    def stop_after_two(root, index, out, cfg_out, **kw):
        fence_a["fence"] = kw.get("fence")
        if index == 2:
            raise KeyboardInterrupt  # run A ends here (its workers would live on)
        return real(root, index, out, cfg_out, **kw)

    monkeypatch.setattr(writer, "write_frame", stop_after_two)
    with pytest.raises(KeyboardInterrupt):
        generate(a, d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    monkeypatch.setattr(writer, "write_frame", real)
    assert fence_a["fence"] is not None
    b = load_scenario(cfg, ["seed=99"])
    generate(b, d, producer=synth.SPEC, workers=1, force=True, progress=False, fsync=False)
    clean = synth.tree_digest(d)
    (task,) = parallel.make_tasks(d, synth.SPEC, a, [5], chunk=1, threads=1, uses_renderer=False,
                                  fsync=False, fence=fence_a["fence"])
    with pytest.raises(FencedOut):
        parallel.run_task(task)
    assert synth.tree_digest(d) == clean and verify(d).ok


@pytest.mark.parametrize(
    "trigger, frames, sigint_at",
    [
        ("first frame, the other worker starting", 8, 0),
        # 3 one-frame tasks on 2 workers: at the end of frame 2 the other worker is idle,
        # waiting for work (before: its KeyboardInterrupt traceback)
        ("a worker idle", 3, 2),
        ("from outside, mid-run", 8, None),
    ],
)
def test_ctrl_c_of_a_two_worker_run_is_one_line_and_resumable(tmp_path, reference, monkeypatch, trigger,
                                                              frames, sigint_at):
    cfg, _ = reference
    d = tmp_path / "ds"
    env = {"LUNARSIM_SYNTH_SLEEP": "0.3", "LUNARSIM_SYNTH_FRAMES": str(frames)}
    if sigint_at is not None:
        env["LUNARSIM_SYNTH_SIGINT_AT"] = str(sigint_at)
    proc = _start(cfg, d, **env)
    try:
        if sigint_at is None:
            _wait_for(lambda: d.exists() and _markers(d) >= 2, proc, "two frames")
            os.killpg(proc.pid, signal.SIGINT)  # what the terminal does on Ctrl-C
        out, err = proc.communicate(timeout=120)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, err
    lines = err.splitlines()
    assert len(lines) == 1 and lines[0].startswith("lunarsim: interrupted"), err
    assert "--resume" in lines[0]
    assert not _live_children(proc.pid)
    monkeypatch.setenv("LUNARSIM_SYNTH_FRAMES", str(frames))
    res = generate(load_scenario(cfg), d, resume=True, workers=1, progress=False, fsync=False)
    ref = tmp_path / "ref"
    generate(load_scenario(cfg), ref, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    assert res.complete and synth.tree_digest(d) == synth.tree_digest(ref)
