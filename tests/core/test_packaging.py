"""The built wheel contains and imports every subpackage (package-dir mapping)."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
SUBPACKAGES = ("lunarsim", "lunarsim.terrain", "lunarsim.render", "lunarsim.datasets", "lunarsim.nav",
               "lunarsim.server", "lunarsim.report")


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [sys.executable, "-m", "build", "--wheel", "--no-isolation", "--outdir", str(out), str(ROOT)],
        check=True,
        capture_output=True,
    )
    (whl,) = out.glob("lunarsim-*.whl")
    return whl


def test_wheel_lists_every_subpackage(wheel):
    names = set(zipfile.ZipFile(wheel).namelist())
    for pkg in SUBPACKAGES:
        assert pkg.replace(".", "/") + "/__init__.py" in names, pkg
    # No generic top-level names (e.g. `datasets` would shadow Hugging Face's).
    tops = {n.split("/")[0] for n in names if not n.split("/")[0].endswith((".dist-info", ".data"))}
    assert tops == {"lunarsim"}
    assert "lunarsim/render/backend.py" in names
    assert "lunarsim/terrain/config.py" in names
    assert "lunarsim/datasets/demo.yaml" in names  # lunarsim demo needs its scenario
    assert "lunarsim/server/codec.py" in names
    assert "lunarsim/report/build.py" in names


def test_wheel_imports_every_subpackage(wheel, tmp_path):
    target = tmp_path / "site"
    subprocess.run(
        [sys.executable, "-m", "pip", "install", "--quiet", "--no-deps", "--target", str(target), str(wheel)],
        check=True,
        capture_output=True,
    )
    # -S: skip site (and the editable install's .pth finder); dependencies come from the venv's
    # site-packages appended after the wheel's target directory.
    code = (
        "import sys; sys.path[:0] = [sys.argv[1]]; sys.path.append(sys.argv[2]);"
        "import importlib;"
        f"mods = [importlib.import_module(m) for m in {SUBPACKAGES!r}];"
        "assert all(m.__file__.startswith(sys.argv[1]) for m in mods), [m.__file__ for m in mods];"
        "import lunarsim.config; print('ok')"
    )
    purelib = sysconfig.get_paths()["purelib"]
    r = subprocess.run(
        [sys.executable, "-S", "-c", code, str(target), purelib], capture_output=True, text=True
    )
    assert r.returncode == 0, r.stderr
    assert r.stdout.strip() == "ok"


def test_editable_install_imports_every_subpackage():
    import importlib

    for pkg in SUBPACKAGES:
        mod = importlib.import_module(pkg)
        assert Path(mod.__file__).resolve().is_relative_to(ROOT)
