"""lunarsim verify: every flipped byte, missing and extra file is reported."""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import pytest

sys.path.insert(0, str(Path(__file__).parent / "support"))
import lunarsim_synth as synth  # noqa: E402

from lunarsim.cli import main  # noqa: E402
from lunarsim.config import load_scenario  # noqa: E402
from lunarsim.datasets import generate, verify  # noqa: E402


@pytest.fixture(scope="module")
def pristine(tmp_path_factory):
    d = tmp_path_factory.mktemp("vf") / "ds"
    generate(load_scenario(None, ["seed=3"]), d, producer=synth.SPEC, workers=1, progress=False, fsync=False)
    return d


@pytest.fixture()
def ds(pristine, tmp_path):
    d = tmp_path / "ds"
    shutil.copytree(pristine, d)
    return d


def test_clean_dataset_verifies(ds, capsys):
    rep = verify(ds)
    assert rep.ok and rep.checked == len(synth.tree_digest(ds)) - 1
    assert main(["verify", str(ds)]) == 0
    assert "OK" in capsys.readouterr().out


@pytest.mark.parametrize("rel", ["frames/000003.png", "layers/000006_range.exr", "tables/poses.csv", "labels/000000.csv"])
def test_a_flipped_byte_is_caught(ds, rel, capsys):
    p = ds / rel
    data = bytearray(p.read_bytes())
    data[len(data) // 2] ^= 0x01  # same size, one bit
    p.write_bytes(bytes(data))
    rep = verify(ds)
    assert rep.corrupt == [rel] and not rep.missing and not rep.extra and not rep.ok
    assert main(["verify", str(ds)]) == 1
    assert f"corrupt  {rel}" in capsys.readouterr().out


def test_missing_and_extra_files(ds, capsys):
    (ds / "frames" / "000004.png").unlink()
    (ds / "labels" / "notes.txt").write_text("hi")
    (ds / "layers" / ".000001_range.exr.lunarsim-tmp-1-ab").write_bytes(b"x")
    rep = verify(ds)
    assert rep.missing == ["frames/000004.png"]
    assert rep.extra == ["labels/notes.txt", "layers/.000001_range.exr.lunarsim-tmp-1-ab"]
    assert rep.corrupt == []
    assert main(["verify", str(ds), "--json"]) == 1
    out = capsys.readouterr().out
    assert '"missing": [' in out and "frames/000004.png" in out


def test_not_a_dataset_is_exit_2(tmp_path, capsys):
    assert main(["verify", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "not a lunarsim dataset" in err and "Traceback" not in err
    f = tmp_path / "x.txt"
    f.write_text("x")
    assert main(["verify", str(f)]) == 2


def _edit_manifest(ds, edit):
    from lunarsim.datasets import manifest as mf

    m = mf.read(ds)
    edit(m)
    mf.write(ds, m, fsync=False)


def _drop_frame(m):
    m["frames"].pop(3)
    m["n_done"] -= 1


def _retarget_file(m):
    files = m["frames"][2]["files"]
    files["frames/000005.png"] = files.pop("frames/000002.png")


EDITS = {
    "scenario.seed": (lambda m: m["scenario"].update(seed=4), ["scenario_sha256", "seeds"]),
    "camera.fov_deg": (lambda m: m["scenario"]["camera"].update(fov_deg=45.0), ["scenario_sha256"]),
    "n_frames": (lambda m: m.update(n_frames=9), ["n_frames = 9: expected 8"]),
    "selection": (lambda m: m["selection"].update(stop=7), ["n_frames = 8: expected 7", "indices"]),
    "sequence_frames": (lambda m: m["selection"].update(sequence_frames=5), ["selection"]),
    "frame list": (_drop_frame, ["frames: indices", "tables.poses: frame column"]),
    "n_done": (lambda m: m.update(n_done=7), ["n_done = 7"]),
    "file of another frame": (_retarget_file, ["does not belong to frame 2"]),
    "scenario_sha256": (lambda m: m.update(scenario_sha256="0" * 64), ["scenario_sha256"]),
    "invalid scenario": (lambda m: m["scenario"]["camera"].update(fov_deg=-1), ["does not validate"]),
}


@pytest.mark.parametrize("what", sorted(EDITS))
def test_an_edited_manifest_is_caught(ds, what, capsys):
    edit, expect = EDITS[what]
    _edit_manifest(ds, edit)
    rep = verify(ds)
    assert not rep.ok and rep.inconsistent, what
    text = "\n".join(rep.inconsistent)
    for e in expect:
        assert e in text, text
    assert main(["verify", str(ds)]) == 1
    out = capsys.readouterr().out
    assert "manifest " in out and "PROBLEMS" in out


def test_scenario_edited_with_its_hash_recomputed_is_still_caught(ds):
    from lunarsim.datasets import manifest as mf

    def edit(m):
        m["scenario"]["seed"] = 4
        m["scenario_sha256"] = mf.scenario_sha256(load_scenario(None, ["seed=4"]))

    _edit_manifest(ds, edit)
    assert any(p.startswith("seeds = ") for p in verify(ds).inconsistent)


def test_poses_table_replaced_with_its_hash_is_caught(ds):
    import hashlib

    p = ds / "tables" / "poses.csv"
    lines = p.read_bytes().splitlines(keepends=True)
    data = b"".join(lines[:4])  # header + 3 of 8 rows
    p.write_bytes(data)

    def edit(m):
        m["files"]["tables/poses.csv"] = {"bytes": len(data), "sha256": hashlib.sha256(data).hexdigest()}

    _edit_manifest(ds, edit)
    rep = verify(ds)
    assert rep.corrupt == [] and any("tables.poses: frame column [0, 1, 2]" in x for x in rep.inconsistent)
