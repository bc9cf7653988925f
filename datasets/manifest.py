"""The dataset manifest: ``manifest.json`` at the root of every dataset directory.

The manifest is part of the dataset's bytes, so it is a deterministic function of the
scenario, the producer and the frames: canonical JSON (sorted keys, one-space indent, no
NaN, trailing newline) with no timestamps, host names, worker counts or durations.

Top-level keys
--------------
``format``            ``"lunarsim-dataset"``
``schema_version``    :data:`MANIFEST_VERSION`
``status``            ``"complete"`` or ``"incomplete"``
``name``, ``scenario``, ``scenario_sha256``
                      the fully resolved scenario (``Scenario.model_dump(mode="json")``)
                      and the SHA-256 of its canonical JSON
``producer``          ``{"name", "version"}``
``selection``         ``{"start", "stop", "sequence_frames"}``: frames [start, stop) of a
                      sequence of ``sequence_frames`` images
``n_frames``          frames in this dataset
``seeds``             root seed, the stream scheme and stage codes (lunarsim.rng.STAGES)
``versions``          python, zlib and package versions that decide the bytes
``layout``            file-name patterns
``tables``            name -> ``{"file" or "per_frame", "columns": {name: type}}``
``files``             dataset-level files -> ``{"sha256", "bytes"}``
``frames``            list of ``{"index", "status", "files", "seeds"}`` in index order
"""

from __future__ import annotations

import hashlib
import json
import platform
import zlib
from collections.abc import Mapping
from importlib.metadata import PackageNotFoundError, version
from pathlib import Path
from typing import Any

from lunarsim.errors import InputError

from .atomic import write_bytes

MANIFEST_NAME = "manifest.json"
FORMAT = "lunarsim-dataset"
MANIFEST_VERSION = 1

#: Distributions whose versions decide the bytes of a dataset.
PACKAGES = (
    "lunarsim",
    "numpy",
    "scipy",
    "scikit-image",
    "pydantic",
    "PyYAML",
    "trimesh",
    "OpenEXR",
    "tifffile",
    "Pillow",
    "mitsuba",
    "drjit",
)

LAYOUT = {
    "image": "frames/{index:06d}.{ext}",
    "layer": "layers/{index:06d}_{layer}.exr",
    "labels": "labels/{index:06d}.csv",
    "frame_table": "{table}/{index:06d}.csv",
    "table": "tables/{table}.csv",
}

SEED_SCHEME = (
    "numpy.random.SeedSequence(seed, spawn_key=(stages[stage], *index)); "
    "frame streams use index = (frame, ...)"
)


def canonical_json(obj: Any) -> str:
    """Deterministic JSON text: sorted keys, one-space indent, trailing newline, no NaN."""
    return json.dumps(obj, sort_keys=True, indent=1, ensure_ascii=True, allow_nan=False) + "\n"


def scenario_tree(scenario) -> dict[str, Any]:
    """The resolved scenario as a plain JSON tree."""
    return scenario.model_dump(mode="json")


def scenario_sha256(scenario) -> str:
    """SHA-256 of the canonical JSON of the resolved scenario."""
    return hashlib.sha256(canonical_json(scenario_tree(scenario)).encode()).hexdigest()


def package_versions() -> dict[str, str | None]:
    """Versions of python, zlib and :data:`PACKAGES` (None when not installed)."""
    out: dict[str, str | None] = {
        "python": platform.python_version(),
        "zlib": zlib.ZLIB_RUNTIME_VERSION,
    }
    for pkg in PACKAGES:
        try:
            out[pkg] = version(pkg)
        except PackageNotFoundError:
            out[pkg] = None
    return out


def header(
    scenario,
    *,
    producer_name: str,
    producer_version: str,
    start: int,
    stop: int,
    sequence_frames: int,
) -> dict[str, Any]:
    """The part of the manifest fixed when a dataset is started."""
    from lunarsim.rng import STAGES

    return {
        "format": FORMAT,
        "schema_version": MANIFEST_VERSION,
        "name": scenario.name,
        "scenario": scenario_tree(scenario),
        "scenario_sha256": scenario_sha256(scenario),
        "producer": {"name": producer_name, "version": producer_version},
        "selection": {"start": start, "stop": stop, "sequence_frames": sequence_frames},
        "n_frames": stop - start,
        "seeds": {"root": scenario.seed, "scheme": SEED_SCHEME, "stages": dict(STAGES)},
        "versions": package_versions(),
        "layout": dict(LAYOUT),
    }


def write(path: Path, manifest: Mapping[str, Any], *, fsync: bool = True) -> None:
    """Atomically write ``manifest.json`` into dataset directory ``path``."""
    write_bytes(Path(path) / MANIFEST_NAME, canonical_json(manifest).encode("ascii"), fsync=fsync)


def read(path: str | Path) -> dict[str, Any]:
    """Read and sanity-check the manifest of a dataset directory.

    Raises
    ------
    InputError
        ``path`` is not a directory, has no manifest, or the manifest is not lunarsim's.
    """
    path = Path(path)
    if not path.exists():
        raise InputError(f"{path}: no such dataset directory")
    if not path.is_dir():
        raise InputError(f"{path}: is a file, expected a dataset directory")
    mpath = path / MANIFEST_NAME
    try:
        text = mpath.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise InputError(
            f"{path}: not a lunarsim dataset ({MANIFEST_NAME} is missing)"
        ) from None
    except (OSError, UnicodeDecodeError) as e:
        raise InputError(f"{mpath}: cannot read ({e})") from None
    try:
        m = json.loads(text)
    except json.JSONDecodeError as e:
        raise InputError(f"{mpath}: line {e.lineno}: malformed JSON: {e.msg}") from None
    if not isinstance(m, dict) or m.get("format") != FORMAT:
        raise InputError(f"{mpath}: format = {m.get('format') if isinstance(m, dict) else m!r}: expected {FORMAT!r}")
    if m.get("schema_version") != MANIFEST_VERSION:
        raise InputError(
            f"{mpath}: schema_version = {m.get('schema_version')!r}: expected {MANIFEST_VERSION}"
        )
    return m


def listed_files(manifest: Mapping[str, Any]) -> dict[str, dict[str, Any]]:
    """Every file the manifest lists: relative path -> {"sha256", "bytes"}."""
    files = dict(manifest.get("files", {}))
    for e in manifest.get("frames", []):
        files.update(e.get("files", {}))
    return files


def tree_diff(a: Any, b: Any, prefix: str = "") -> list[str]:
    """Field paths where two JSON trees differ, as ``path: a != b`` lines."""
    if isinstance(a, dict) and isinstance(b, dict):
        out = []
        for k in sorted(set(a) | set(b)):
            p = f"{prefix}.{k}" if prefix else str(k)
            if k not in a:
                out.append(f"{p}: absent in the dataset, {b[k]!r} now")
            elif k not in b:
                out.append(f"{p}: {a[k]!r} in the dataset, absent now")
            else:
                out.extend(tree_diff(a[k], b[k], p))
        return out
    if a != b:
        return [f"{prefix or '<root>'}: {a!r} in the dataset, {b!r} now"]
    return []
