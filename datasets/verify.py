"""``lunarsim verify DIR``: re-hash every file of a dataset against its manifest.

Reports files that are *missing*, *corrupt* (size or SHA-256 differs from the manifest) and
*extra* (present on disk, listed nowhere; temporary files and a leftover ``.lunarsim/`` work
directory count as extra), and whether the dataset is complete.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import manifest as mf
from .manifest import listed_files

_BLOCK = 1 << 20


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
    incomplete: str | None = None

    @property
    def ok(self) -> bool:
        return not (self.missing or self.corrupt or self.extra or self.incomplete)

    def lines(self) -> list[str]:
        """Human-readable report, one problem per line, then a summary."""
        out = [f"missing  {p}" for p in self.missing]
        out += [f"corrupt  {p}" for p in self.corrupt]
        out += [f"extra    {p}" for p in self.extra]
        if self.incomplete:
            out.append(f"incomplete: {self.incomplete}")
        verdict = "OK" if self.ok else "PROBLEMS"
        out.append(
            f"{self.path}: {verdict}: {self.checked} files checked, {len(self.missing)} missing, "
            f"{len(self.corrupt)} corrupt, {len(self.extra)} extra"
        )
        return out

    def to_dict(self) -> dict[str, Any]:
        return {
            "path": str(self.path), "ok": self.ok, "checked": self.checked,
            "missing": self.missing, "corrupt": self.corrupt, "extra": self.extra,
            "incomplete": self.incomplete,
        }


def _marker_files(root: Path) -> set[str]:
    out: set[str] = set()
    for p in (root / ".lunarsim" / "done").glob("*.json"):
        try:
            out |= set(json.loads(p.read_text(encoding="utf-8")).get("files", {}))
        except (OSError, ValueError):
            continue
    return out


def verify(path: str | Path) -> VerifyReport:
    """Check every file of a dataset against the manifest (InputError if not a dataset)."""
    root = Path(path)
    m = mf.read(root)
    rep = VerifyReport(root)
    files = listed_files(m)
    for rel in sorted(files):
        info = files[rel]
        p = root / rel
        try:
            digest, size = sha256_file(p)
        except FileNotFoundError:
            rep.missing.append(rel)
            continue
        except (IsADirectoryError, PermissionError, OSError):
            rep.corrupt.append(rel)
            continue
        rep.checked += 1
        if size != info.get("bytes") or digest != info.get("sha256"):
            rep.corrupt.append(rel)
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
