"""``lunarsim verify DIR``: check a dataset against its manifest, and the manifest against itself.

Trusts nothing the manifest says without a cross-check:

- *inconsistent*: the manifest's own claims (:func:`manifest_problems`): the scenario
  validates and its SHA-256, recomputed from the resolved scenario, is the recorded one; the
  header (name, root seed, seed scheme, layout, ``n_frames``) is what that scenario and the
  selection give; the selection is a range of the sequence; the frame list holds exactly
  the selected indices, in order, each done frame's files named after its index (one image
  in the scenario's format); ``n_done`` counts the done frames; a complete dataset lists the
  poses table; the poses table has one row per frame with the frame's index.
- *missing*, *corrupt* (size or SHA-256 differs from the manifest) and *extra* files
  (present on disk, listed nowhere; temporary files and a leftover ``.lunarsim/`` work
  directory count as extra), and whether the dataset is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from lunarsim.errors import ConfigError, InputError

from . import manifest as mf
from .manifest import listed_files

_BLOCK = 1 << 20
#: Header keys recomputed from the scenario and the selection (``versions`` may differ from
#: the verifying environment and is not checked).
_DERIVED = ("format", "schema_version", "name", "scenario_sha256", "producer", "n_frames", "seeds", "layout")


def sha256_file(path: str | Path) -> tuple[str, int]:
    """(hex SHA-256, size in bytes) of a file, read in 1 MiB blocks."""
    h = hashlib.sha256()
    n = 0
    with open(path, "rb") as f:
        while block := f.read(_BLOCK):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


@dataclass
class VerifyReport:
    """Outcome of :func:`verify`."""

    path: Path
    checked: int = 0
    missing: list[str] = field(default_factory=list)
    corrupt: list[str] = field(default_factory=list)
    extra: list[str] = field(default_factory=list)
    inconsistent: list[str] = field(default_factory=list)
    """Claims of the manifest that its own content contradicts."""
    incomplete: str | None = None

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.extra or self.inconsistent or self.incomplete)

    def lines(self) -> list[str]:
        """Human-readable report, one problem per line, then a summary."""
        out = [f"manifest {p}" for p in self.inconsistent]
        out += [f"missing  {p}" for p in self.missing]
        out += [f"corrupt  {p}" for p in self.corrupt]
        out += [f"extra    {p}" for p in self.extra]
        if self.incomplete:
            out.append(f"incomplete: {self.incomplete}")
        verdict = "OK" if self.ok else "PROBLEMS"
        out.append(
            f"{self.path}: {verdict}: {self.checked} files checked, {len(self.inconsistent)} manifest "
            f"inconsistencies, {len(self.missing)} missing, {len(self.corrupt)} corrupt, "
            f"{len(self.extra)} extra"
        )
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "ok": self.ok, "checked": self.checked,
            "inconsistent": self.inconsistent, "missing": self.missing, "corrupt": self.corrupt,
            "extra": self.extra, "incomplete": self.incomplete,
        }


# --------------------------------------------------------------------------- the manifest itself


def _selection(m: Mapping[str, Any]) -> tuple[int, int, int] | None:
    sel = m.get("selection")
    if not isinstance(sel, Mapping):
        return None
    vals = tuple(sel.get(k) for k in ("start", "stop", "sequence_frames"))
    if not all(isinstance(v, int) and not isinstance(v, bool) for v in vals):
        return None
    return vals  # type: ignore[return-value]


def _frame_file_problems(index: int, files: Mapping[str, Any], image_ext: str) -> list[str]:
    """Files of one frame that are not named after it; a missing or second image."""
    own = re.compile(rf"^(frames/{index:06d}\.(png|tiff)|layers/{index:06d}_[^/]+\.exr|[^/]+/{index:06d}\.csv)$")
    out = [f"frames[{index}]: file {rel!r} does not belong to frame {index}" for rel in files if not own.match(rel)]
    images = [rel for rel in files if rel.startswith("frames/")]
    if images != [f"frames/{index:06d}.{image_ext}"]:
        out.append(f"frames[{index}]: images {images}: expected ['frames/{index:06d}.{image_ext}'] "
                   f"(output.image_format of the scenario)")
    return out


def _frame_list_problems(m: Mapping[str, Any], start: int, stop: int, image_ext: str) -> list[str]:
    frames = m.get("frames")
    if not isinstance(frames, list) or not all(isinstance(e, Mapping) for e in frames):
        return ["frames: not a list of frame entries"]
    out = []
    indices = [e.get("index") for e in frames]
    if indices != list(range(start, stop)):
        out.append(f"frames: indices {_short(indices)}: expected {start}..{stop - 1} in order (the selection)")
    done = [e for e in frames if e.get("status") == "done"]
    if any(e.get("status") not in ("done", "pending") for e in frames):
        out.append("frames: a status other than 'done' or 'pending'")
    if m.get("n_done") != len(done):
        out.append(f"n_done = {m.get('n_done')!r}: the frame list has {len(done)} done frames")
    if m.get("status") == "complete" and len(done) != len(frames):
        out.append(f"status = 'complete' with {len(frames) - len(done)} frames not done")
    for e in done:
        if isinstance(e.get("index"), int):
            out += _frame_file_problems(e["index"], e.get("files") or {}, image_ext)
    return out


def _short(xs: list) -> str:
    return repr(xs) if len(xs) <= 8 else f"[{', '.join(map(repr, xs[:4]))}, ..., {xs[-1]!r}] ({len(xs)})"


def manifest_problems(m: Mapping[str, Any]) -> list[str]:
    """Inconsistencies of a manifest with itself (see the module documentation), one line each.

    Recomputes the scenario hash and the header from the resolved scenario it records;
    an edited ``scenario.seed``, ``camera.fov_deg`` or ``n_frames`` shows here.
    """
    from lunarsim.config import validate

    out: list[str] = []
    try:
        scenario = validate(m.get("scenario") or {}, source="scenario")
    except ConfigError as e:
        return [f"scenario does not validate: {e}"]
    sel = _selection(m)
    if sel is None or not 0 <= sel[0] < sel[1] <= sel[2]:
        return [*out, f"selection = {m.get('selection')!r}: expected 0 <= start < stop <= sequence_frames"]
    start, stop, n_seq = sel
    producer = m.get("producer") if isinstance(m.get("producer"), Mapping) else {}
    want = mf.header(scenario, producer_name=str(producer.get("name")), producer_version=str(producer.get("version")),
                     start=start, stop=stop, sequence_frames=n_seq)
    if mf.scenario_tree(scenario) != m.get("scenario"):
        diff = mf.tree_diff(m.get("scenario"), mf.scenario_tree(scenario))
        out.append(f"scenario: not in resolved form ({'; '.join(diff[:3])})")
    for key in _DERIVED:
        if m.get(key) != want[key]:
            out.append(f"{key} = {_clip(m.get(key))}: expected {_clip(want[key])} from the manifest's "
                       f"scenario{' and selection' if key == 'n_frames' else ''}")
    out += _frame_list_problems(m, start, stop, "tiff" if scenario.output.image_format == "tiff" else "png")
    tables = m.get("tables") if isinstance(m.get("tables"), Mapping) else {}
    files = m.get("files") if isinstance(m.get("files"), Mapping) else {}
    for name, t in tables.items():
        if isinstance(t, Mapping) and "file" in t and t["file"] not in files:
            out.append(f"tables.{name}: file {t['file']!r} is not listed in files")
    if m.get("status") == "complete" and "poses" not in tables:
        out.append("status = 'complete' without the poses table")
    return out


def _clip(v: Any, n: int = 80) -> str:
    r = repr(v)
    return r if len(r) <= n else r[: n - 3] + "..."


def _poses_problems(root: Path, m: Mapping[str, Any]) -> list[str]:
    """The poses table: one row per frame of the frame list, with its index."""
    from .reader import read_table

    meta = m.get("tables", {}).get("poses")
    if not isinstance(meta, Mapping) or "file" not in meta:
        return []
    try:
        frames = read_table(root / meta["file"], meta.get("columns")).get("frame")
    except InputError as e:
        return [f"tables.poses: {e}"]
    want = [e.get("index") for e in m.get("frames", [])]
    if frames is None or frames.tolist() != want:
        got = [] if frames is None else frames.tolist()
        return [f"tables.poses: frame column {_short(got)}: expected the frame list {_short(want)}"]
    return []


# --------------------------------------------------------------------------- files


def _marker_files(root: Path) -> set[str]:
    out: set[str] = set()
    for p in (root / ".lunarsim" / "done").glob("*.json"):
        try:
            out |= set(json.loads(p.read_text(encoding="utf-8")).get("files", {}))
        except (OSError, ValueError):
            continue
    return out


def _hash_files(root: Path, files: Mapping[str, Mapping[str, Any]], rep: VerifyReport) -> None:
    for rel in sorted(files):
        info = files[rel]
        try:
            digest, size = sha256_file(root / rel)
        except FileNotFoundError:
            rep.missing.append(rel)
            continue
        except OSError:
            rep.corrupt.append(rel)
            continue
        rep.checked += 1
        if size != info.get("bytes") or digest != info.get("sha256"):
            rep.corrupt.append(rel)


def verify(path: str | Path) -> VerifyReport:
    """Check a dataset: its manifest against itself, every file against the manifest
    (InputError if not a dataset)."""
    root = Path(path)
    m = mf.read(root)
    rep = VerifyReport(root)
    rep.inconsistent = manifest_problems(m)
    files = listed_files(m)
    _hash_files(root, files, rep)
    if "tables/poses.csv" in files and "tables/poses.csv" not in rep.corrupt + rep.missing:
        rep.inconsistent += _poses_problems(root, m)
    known = set(files) | {mf.MANIFEST_NAME}
    complete = m.get("status") == "complete"
    if not complete:  # frames finished after the manifest was last written are not extra
        known |= _marker_files(root)
    for dirpath, dirs, names in os.walk(root):
        dirs.sort()
        for name in sorted(names):
            rel = Path(dirpath, name).relative_to(root).as_posix()
            if rel in known or (not complete and rel.startswith(".lunarsim/")):
                continue
            rep.extra.append(rel)
    if not complete:
        rep.incomplete = (
            f"{m.get('n_done', 0)} of {m.get('n_frames')} frames recorded; "
            "finish with lunarsim generate --resume"
        )
    return rep
