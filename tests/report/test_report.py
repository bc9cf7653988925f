"""``lunarsim report``: small fake result folders (no rendering) -> index.html + report.pdf;
every figure, table and input hash is in the page, the PDF has one page per figure, bad input
exits 2, a foreign output folder is left untouched, and headless Chromium loads every figure."""

from __future__ import annotations

import base64
import csv
import hashlib
import json
import re
from pathlib import Path

import numpy as np
import pytest
from matplotlib.figure import Figure

from lunarsim.cli import main
from lunarsim.errors import InputError, OutputError
from lunarsim.report import build_report, check_in_browser, find_browser, recognise
from lunarsim.report.browser import INSTALL_HINT

IMG = re.compile(r'<img src="data:([^;]+);base64,([^"]+)"')


def png(path: Path, seed: int = 0) -> Path:
    """A small matplotlib PNG figure."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = Figure(figsize=(2, 1.5))
    ax = fig.add_subplot()
    ax.plot(np.random.default_rng(seed).random(5))
    ax.set_xlabel("x [m]")
    fig.savefig(path, format=path.suffix.lstrip("."), dpi=40)
    return path


def write_csv(path: Path, rows: list[dict]) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    with path.open("w", newline="", encoding="utf-8") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return path


def write_json(path: Path, doc) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1), encoding="utf-8")
    return path


def make_dataset(root: Path, n: int = 4) -> Path:
    """A dataset-like folder: manifest, frames (PNG), labels, poses with positions, IMU and
    altimeter tables, laid out as ``lunarsim generate`` writes them."""
    rng = np.random.default_rng(1)
    frames = []
    for k in range(n):
        import matplotlib.image as mpimg

        img = root / "frames" / f"{k:06d}.png"
        img.parent.mkdir(parents=True, exist_ok=True)
        mpimg.imsave(img, rng.random((24, 32)), cmap="gray")
        lab = write_csv(root / "labels" / f"{k:06d}.csv",
                        [{"crater_id": 7, "u_px": 10.0, "v_px": 12.0, "a_px": 4.0, "b_px": 3.0, "angle_rad": 0.3,
                          "visible": True}])
        frames.append({"index": k, "status": "done", "seeds": {},
                       "files": {f"frames/{k:06d}.png": {"bytes": img.stat().st_size, "sha256": "0" * 64},
                                 f"labels/{k:06d}.csv": {"bytes": lab.stat().st_size, "sha256": "0" * 64}}})
    r = 1_737_400.0 + 15_000.0 - 1000.0 * np.arange(n)
    lon = np.radians(20 + 0.1 * np.arange(n))
    write_csv(root / "tables" / "poses.csv",
              [{"frame": k, "t_s": 10.0 * k, "altitude_m": r[k] - 1_737_400.0, "position_mid_pf_m_x": r[k] * np.cos(lon[k]),
                "position_mid_pf_m_y": r[k] * np.sin(lon[k]), "position_mid_pf_m_z": 0.0} for k in range(n)])
    write_csv(root / "tables" / "imu.csv", [{"index": i, "t": 0.5 * i, "gyro_x": 1e-3 * i, "gyro_y": 0.0,
                                            "accel_z": 1.62} for i in range(20)])
    write_csv(root / "tables" / "altimeter.csv", [{"index": i, "t": 2.0 * i, "range_m": 15000.0 - 100 * i, "valid": 1}
                                                  for i in range(5)])
    scenario = {"name": "demo", "seed": 11, "camera": {"width_px": 32, "height_px": 24, "fov_deg": 30.0},
                "trajectory": {"kind": "descent", "images": {"count": n}}, "output": {"image_format": "png",
                                                                                     "layers": ["range"]}}
    write_json(root / "manifest.json", {
        "format": "lunarsim-dataset", "schema_version": 1, "name": "demo", "status": "complete", "n_frames": n,
        "n_done": n, "selection": {"start": 0, "stop": n, "sequence_frames": n}, "producer": {"name": "fake"},
        "scenario": scenario, "seeds": {"root": 11, "stages": {"render.mitsuba": 10}},
        "versions": {"lunarsim": "0.1.0", "numpy": "2.0.0", "mitsuba": "3.9.1"},
        "tables": {"poses": {"file": "tables/poses.csv"}, "imu": {"file": "tables/imu.csv"},
                   "altimeter": {"file": "tables/altimeter.csv"}, "labels": {"per_frame": "labels/{index:06d}.csv"}},
        "files": {"tables/poses.csv": {"bytes": 1, "sha256": "0" * 64}}, "frames": frames})
    return root


def make_score(root: Path) -> Path:
    write_json(root / "summary.json", {
        "dataset": "/data/demo", "detector": "baseline", "thresholds": {"centre_px": 2.0},
        "summary": {"all": {"frames": 4, "tp": 30, "detection_rate": 0.75}, "visible": {"frames": 4, "tp": 28,
                                                                                        "detection_rate": 0.8125}},
        "identification": {"identified": 3, "matching_rate": 0.5}})
    write_csv(root / "frames.csv", [{"frame": k, "setting": "all", "tp": 7 + k} for k in range(4)])
    png(root / "rates_vs_size.png", 2)
    return root


def make_sweep(root: Path) -> Path:
    write_json(root / "sweep.json", {"version": 1, "sweep": {"name": "sun", "design": "grid", "seed": 5,
                                                            "frames_per_point": 2, "parameters": {
                                                                "illumination.sun_elevation_deg": {"values": [20, 60]}}},
                                     "base_tree": {"seed": 5, "camera": {"width_px": 48}}, "points": [{}, {}],
                                     "sha256": "ab" * 32, "detector": "baseline"})
    write_csv(root / "results.csv", [{"point": p, "frame": f, "illumination.sun_elevation_deg": [20, 60][p],
                                      "detection_rate": 0.5 + 0.1 * f} for p in range(2) for f in range(2)])
    write_csv(root / "points.csv", [{"point": p, "illumination.sun_elevation_deg": [20, 60][p], "detection_rate": 0.55}
                                    for p in range(2)])
    png(root / "figures" / "a_detection_matching.png", 3)
    (root / "figures" / "a_detection_matching.pdf").write_bytes(b"%PDF-1.4 not shown")
    return root


def make_terrain(root: Path) -> Path:
    write_json(root / "patch.json", {"shape": [65, 65], "resolution_m": 2.0, "seed": 2026})
    write_json(root / "terrain_stats.json", {"slopes": {"median_deg": 7.5}, "hurst": {"H": 0.6}, "files": ["x"]})
    png(root / "shaded.png", 4)
    png(root / "sfd_cumulative.png", 5)
    write_csv(root / "catalog.csv", [{"crater_id": i, "diameter_m": 10.0 + i} for i in range(15)])
    return root


def make_sensor(root: Path) -> Path:
    """As ``lunarsim sensor characterize`` writes it."""
    write_json(root / "results.json", {"standard": "EMVA 1288 (photon transfer method), lunarsim simulation",
                                       "system_gain_dn_per_e": 0.25, "read_noise_e": 12.0,
                                       "levels_dn": list(range(50))})
    png(root / "photon_transfer.png", 8)
    png(root / "snr.png", 9)
    return root


def make_montecarlo(root: Path) -> Path:
    """A result kind the report does not know: summary.json, a CSV and PNG + SVG figures."""
    write_json(root / "summary.json", {"runs": 20, "position_error_m": {"median": 12.5, "p90": 40.0}, "seed": 99,
                                       "versions": {"lunarsim": "0.1.0"}})
    write_csv(root / "runs.csv", [{"run": i, "error_m": 10.0 + i} for i in range(20)])
    png(root / "errors.png", 6)
    png(root / "nees.svg", 7)
    return root


@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> list[Path]:
    tmp = tmp_path_factory.mktemp("inputs")
    return [make_dataset(tmp / "ds"), make_score(tmp / "score"), make_sweep(tmp / "sweep"),
            make_terrain(tmp / "terrain"), make_montecarlo(tmp / "mc"), make_sensor(tmp / "sensor")]


#: Figures each input contributes: dataset (contact sheet, trajectory, sensors), score, sweep
#: (the PDF copy is skipped), terrain, Monte Carlo (PNG + SVG), sensor.
N_FIGURES = 3 + 1 + 1 + 2 + 2 + 2


@pytest.fixture(scope="module")
def report(inputs, tmp_path_factory):
    out = tmp_path_factory.mktemp("rep") / "report"
    assert main(["report", *map(str, inputs), "-o", str(out)]) == 0
    return out


def test_kinds_are_recognised(inputs):
    assert [recognise(p) for p in inputs] == ["dataset", "score", "sweep", "terrain", "results", "sensor"]


def test_navigate_and_montecarlo_folders_are_not_taken_for_score_or_dataset(tmp_path):
    # lunarsim navigate writes summary.json + frames.csv (no detector); lunarsim montecarlo a
    # manifest.json of its own kind with its figures in figures/
    nav = tmp_path / "nav"
    write_json(nav / "summary.json", {"final_position_error_m": 0.4, "suite": {"crater": True}})
    write_csv(nav / "frames.csv", [{"frame": i, "matches": 30 + i} for i in range(3)])
    png(nav / "errors.png", 3)
    mc = tmp_path / "mc"
    write_json(mc / "manifest.json", {"kind": "lunarsim.montecarlo", "schema_version": 1, "seeds": {"root": 1}})
    write_json(mc / "summary.json", {"runs": 4})
    png(mc / "figures" / "errors_position.png", 4)
    assert [recognise(nav), recognise(mc)] == ["results", "results"]
    out = tmp_path / "rep"
    assert main(["report", str(nav), str(mc), "-o", str(out)]) == 0
    html = (out / "index.html").read_text()
    assert html.count("<img") == 2


def test_html_has_every_figure_table_and_section(report, inputs):
    page = (report / "index.html").read_text(encoding="utf-8")
    imgs = IMG.findall(page)
    assert len(imgs) == N_FIGURES
    assert page.count("<figcaption>") == N_FIGURES
    assert {m for m, _ in imgs} == {"image/png", "image/svg+xml"}
    embedded = {hashlib.sha256(base64.b64decode(b)).hexdigest() for _, b in imgs}
    for f in ("score/rates_vs_size.png", "sweep/figures/a_detection_matching.png", "terrain/shaded.png",
              "terrain/sfd_cumulative.png", "mc/errors.png", "mc/nees.svg", "sensor/snr.png"):
        p = inputs[0].parent / f
        assert hashlib.sha256(p.read_bytes()).hexdigest() in embedded, f  # byte-identical
    for s in range(1, len(inputs) + 1):  # table of contents -> sections
        assert f'href="#s{s}"' in page and f'id="s{s}"' in page
    assert "<details><summary>Resolved scenario of 1. Dataset demo" in page
    assert page.count("<table>") >= 15
    # the score table: one column per setting, the metric rows with their values
    assert "<th>metric</th><th>all</th><th>visible</th>" in page
    assert re.search(r"<td[^>]*>detection_rate</td><td[^>]*>0.75</td><td[^>]*>0.8125</td>", page)
    assert "showing 10 of 15 rows of catalog.csv" in page
    assert "Photon transfer curve (EMVA 1288)" in page and re.search(r"<td[^>]*>read_noise_e</td><td[^>]*>12</td>", page)
    assert "http://" not in page.replace("http://www.w3.org/2000/svg", "") and "https://" not in page
    assert "a_detection_matching.pdf" not in page


def test_provenance_hashes_match_the_inputs(report, inputs):
    page = (report / "index.html").read_text(encoding="utf-8")
    doc = json.loads((report / "report.json").read_text(encoding="utf-8"))
    assert doc["format"] == "lunarsim-report" and doc["status"] == "complete"
    listed = {Path(f["path"]): f["sha256"] for f in doc["input_files"]}
    root = inputs[0].parent
    for rel in ("ds/manifest.json", "ds/tables/poses.csv", "ds/tables/imu.csv", "ds/frames/000000.png",
                "score/summary.json", "sweep/results.csv", "terrain/terrain_stats.json", "mc/runs.csv"):
        assert (root / rel).absolute() in listed, rel
    for path, sha in listed.items():
        assert sha == hashlib.sha256(path.read_bytes()).hexdigest(), path
        assert sha in page and str(path) in page
    assert doc["files"]["index.html"] == hashlib.sha256((report / "index.html").read_bytes()).hexdigest()
    # versions recorded by the inputs and of this environment; seeds
    assert "<th>package</th><th>report environment</th>" in page and "mitsuba" in page and "matplotlib" in page
    assert re.search(r"<td[^>]*>root</td><td[^>]*>11</td>", page)  # the dataset's root seed
    assert re.search(r"<td[^>]*>sweep</td><td[^>]*>5</td>", page)


def test_pdf_has_a_title_page_and_one_page_per_figure(report):
    data = (report / "report.pdf").read_bytes()
    assert data.startswith(b"%PDF")
    assert len(re.findall(rb"/Type\s*/Page\b(?!s)", data)) == 1 + N_FIGURES


def test_bad_inputs_exit_2_and_name_the_path(tmp_path, capsys, inputs):
    missing = tmp_path / "nope"
    assert main(["report", str(missing), "-o", str(tmp_path / "r1")]) == 2
    err = capsys.readouterr().err
    assert str(missing) in err and "no such folder" in err and "expected a dataset" in err
    assert "Traceback" not in err
    junk = tmp_path / "junk"
    junk.mkdir()
    (junk / "notes.txt").write_text("hello")
    assert main(["report", str(inputs[1]), str(junk), "-o", str(tmp_path / "r2")]) == 2
    err = capsys.readouterr().err
    assert str(junk) in err and "no figures or CSV tables" in err and "*.png" in err
    assert not (tmp_path / "r1").exists() and not (tmp_path / "r2").exists()  # nothing written
    with pytest.raises(InputError, match="not a folder"):
        build_report([junk / "notes.txt"], tmp_path / "r3")
    bad = write_json(tmp_path / "bad" / "manifest.json", {"format": "something-else"}).parent
    with pytest.raises(InputError, match="format"):
        build_report([bad], tmp_path / "r4")
    assert main(["report", str(inputs[1]), "-o", str(tmp_path / "r5"), "--max-rows", "0"]) == 2
    assert "--max-rows = 0" in capsys.readouterr().err


def test_foreign_output_folder_is_refused_and_untouched(tmp_path, capsys, inputs):
    out = tmp_path / "mine"
    out.mkdir()
    (out / "thesis.tex").write_text("precious")
    (out / "index.html").write_text("<p>my page</p>")
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    assert main(["report", str(inputs[1]), "-o", str(out)]) == 2
    err = capsys.readouterr().err
    assert str(out) in err and "not a lunarsim report" in err and "Traceback" not in err
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    with pytest.raises(InputError, match="also the output"):
        build_report([inputs[1]], inputs[1])
    f = tmp_path / "file"
    f.write_text("x")
    with pytest.raises(OutputError, match="is a file"):
        build_report([inputs[1]], f)


def test_rerun_replaces_a_previous_report(tmp_path, inputs):
    out = tmp_path / "rep"
    first = build_report([inputs[1]], out)
    assert first.n_figures == 1
    (out / "screenshot.png").write_bytes(b"old")  # stale: belongs to the previous page
    again = build_report([inputs[3], inputs[4]], out, write_pdf=False)
    assert again.n_figures == 4
    assert sorted(p.name for p in out.iterdir()) == ["index.html", "report.json"]
    assert "Terrain terrain" in (out / "index.html").read_text(encoding="utf-8")


def test_dataset_section_reads_info_and_sensor_tables(tmp_path, inputs):
    res = build_report([inputs[0]], tmp_path / "r", write_pdf=False)
    (sec,) = res.sections
    facts = dict(sec.facts)
    assert facts["frames"] == "4" and facts["seed"] == "11" and facts["image"] == "32x24 png"
    assert facts["tables"] == "altimeter, imu, labels, poses"
    sensors = next(t for t in sec.tables if t.title == "Navigation sensors")
    assert [r[:3] for r in sensors.rows] == [["imu", "tables/imu.csv", "20"], ["altimeter", "tables/altimeter.csv", "5"]]
    assert [f.caption.split(":")[0] for f in sec.figures] == ["Example frames", "Trajectory",
                                                             "Navigation-sensor measurements vs time (first columns of each table)"]
    assert "ground track" in sec.figures[1].caption


@pytest.mark.skipif(find_browser() is None, reason=INSTALL_HINT)
def test_headless_chromium_loads_every_figure(inputs, tmp_path):
    out = tmp_path / "report"
    assert main(["report", *map(str, inputs), "-o", str(out), "--check"]) == 0
    shot = out / "screenshot.png"
    assert shot.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and shot.stat().st_size > 10_000
    doc = json.loads((out / "report.json").read_text())
    assert doc["browser_check"] == {"figures_loaded": N_FIGURES, "figures_total": N_FIGURES,
                                    "screenshot": "screenshot.png"}
    # the check can fail: a corrupted image is not counted as loaded
    page = (out / "index.html").read_text(encoding="utf-8")
    broken = tmp_path / "broken.html"
    broken.write_text(page.replace('<img src="data:image/png;base64,', '<img src="data:image/png;base64,AAAA', 1),
                      encoding="utf-8")
    chk = check_in_browser(broken)
    assert (chk.loaded, chk.total) == (N_FIGURES - 1, N_FIGURES) and not chk.ok


def test_no_browser_is_a_clear_error(tmp_path, report, monkeypatch):
    monkeypatch.setenv("PATH", str(tmp_path))
    from lunarsim.errors import BackendError

    with pytest.raises(BackendError, match="chromium not installed"):
        check_in_browser(report / "index.html")


def test_report_imports_no_renderer(inputs, tmp_path):
    """The report reads files only: building one loads neither lunarsim.render nor Mitsuba."""
    import subprocess
    import sys

    code = ("import sys; from lunarsim.report import build_report; "
            "build_report(sys.argv[1:-1], sys.argv[-1]); "
            "bad = [m for m in sys.modules if m.startswith(('lunarsim.render', 'mitsuba', 'drjit'))]; "
            "assert not bad, bad; print('ok')")
    r = subprocess.run([sys.executable, "-c", code, *map(str, inputs), str(tmp_path / "r")],
                       capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"
