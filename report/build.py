"""Build a report folder from result folders: ``index.html``, ``report.pdf``, ``report.json``.

Every input is read (and checked) before anything is written. The output folder is either
new, empty, or a previous report (its ``report.json`` says ``format: lunarsim-report``);
anything else is refused and left untouched. Files are written atomically (temporary sibling,
then rename), ``report.json`` first with ``status: writing`` so that an interrupted run still
marks the folder as a report a rerun may replace, and last with ``status: complete``.
"""

from __future__ import annotations

import contextlib
import hashlib
import importlib.metadata
import json
import logging
import os
import platform
from dataclasses import dataclass
from datetime import datetime, timezone
from pathlib import Path
from typing import Any

from lunarsim.datasets.atomic import make_dirs, write_bytes
from lunarsim.errors import InputError, OutputError

from . import html, pdf
from .kinds import read_section
from .model import InputFile, Section
from .sources import MAX_ROWS, Sources

log = logging.getLogger(__name__)

REPORT_FORMAT = "lunarsim-report"
REPORT_MANIFEST = "report.json"
INDEX = "index.html"
PDF = "report.pdf"
SCREENSHOT = "screenshot.png"
SCHEMA_VERSION = 1

#: Distributions whose versions the provenance lists for the running environment.
ENV_PACKAGES = ("lunarsim", "numpy", "scipy", "matplotlib", "mitsuba", "drjit", "pydantic", "scikit-image",
                "trimesh", "OpenEXR", "tifffile", "numba", "pyarrow", "dask")


@dataclass(frozen=True)
class ReportResult:
    """What :func:`build_report` wrote.

    Attributes
    ----------
    path : Path
        The report folder.
    files : list of Path
        Files written (``index.html``, ``report.pdf`` when asked, ``report.json``).
    sections : list of Section
        One per input, in order.
    inputs : list of InputFile
        Every input file read, with its SHA-256.
    """

    path: Path
    files: list[Path]
    sections: list[Section]
    inputs: list[InputFile]

    @property
    def n_figures(self) -> int:
        return sum(len(s.figures) for s in self.sections)

    @property
    def n_tables(self) -> int:
        return sum(len(s.tables) for s in self.sections)


def environment_versions() -> dict[str, str]:
    """Python and the installed versions of :data:`ENV_PACKAGES` (read from package metadata;
    nothing is imported)."""
    out = {"python": platform.python_version()}
    for name in ENV_PACKAGES:
        with contextlib.suppress(importlib.metadata.PackageNotFoundError):
            out[name] = importlib.metadata.version(name)
    return out


def read_manifest(out: Path) -> dict[str, Any] | None:
    """The ``report.json`` of a previous report in ``out``, or None when it is not one."""
    try:
        doc = json.loads((out / REPORT_MANIFEST).read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
    return doc if isinstance(doc, dict) and doc.get("format") == REPORT_FORMAT else None


def check_output(out: Path, inputs: list[Path]) -> dict[str, Any] | None:
    """Refuse an output that is a file, an input, or a non-empty folder that is not a report.

    Returns the previous report's manifest (or None).
    """
    out = out.absolute()
    for p in inputs:
        if p == out:
            raise InputError(f"DIR = {str(p)!r} is also the output folder (-o); write the report elsewhere")
    if not out.exists():
        return None
    if not out.is_dir():
        raise OutputError(f"-o {out}: exists and is a file, not a report folder; choose another path")
    prev = read_manifest(out)
    if prev is None and any(out.iterdir()):
        raise OutputError(f"-o {out}: the folder exists and is not a lunarsim report (no {REPORT_MANIFEST} with "
                          f"format {REPORT_FORMAT!r}); refusing to write into it: choose a new folder or remove it")
    return prev


def _manifest(status: str, sections: list[Section], prov: dict[str, Any], files: dict[str, str]) -> bytes:
    doc = {"format": REPORT_FORMAT, "schema_version": SCHEMA_VERSION, "status": status, "created": prov["created"],
           "command": prov["command"], "environment": prov["environment"],
           "inputs": [{"path": str(s.path), "kind": s.kind, "title": s.title, "figures": len(s.figures),
                       "tables": len(s.tables)} for s in sections],
           "input_files": [{"path": str(f.path), "bytes": f.bytes, "sha256": f.sha256} for f in prov["files"]],
           "files": files}
    return (json.dumps(doc, indent=1) + "\n").encode("utf-8")


def build_report(inputs: list[str | os.PathLike], out: str | os.PathLike, *, title: str | None = None,
                 max_rows: int = MAX_ROWS, write_pdf: bool = True, command: str = "") -> ReportResult:
    """Read the result folders ``inputs`` and write the report into ``out``.

    Parameters
    ----------
    inputs : list of path-like
        Result folders (datasets, sweeps, score, terrain, sensor or any folder with figures
        or CSV tables; see :mod:`lunarsim.report.kinds`).
    out : path-like
        Report folder: new, empty or a previous report.
    title : str, optional
        Report title (default ``lunarsim report: <input names>``).
    max_rows : int
        Rows shown of each CSV table.
    write_pdf : bool
        Also write ``report.pdf``.
    command : str
        The command line, recorded in the provenance.

    Raises
    ------
    InputError
        An input is missing, not a folder, or holds nothing a report can show.
    OutputError
        ``out`` is not a report folder, or cannot be written.
    """
    if not inputs:
        raise InputError("DIR: no input folders given; expected one or more result folders")
    if max_rows < 1:
        raise InputError(f"--max-rows = {max_rows!r}: expected a positive number of rows")
    paths = [Path(p).absolute() for p in inputs]
    out = Path(out).absolute()
    check_output(out, paths)
    src = Sources(max_rows=max_rows)
    sections = [read_section(src, p) for p in paths]
    for i, s in enumerate(sections, 1):
        s.index = i
    title = title or "lunarsim report: " + ", ".join(p.name for p in paths)
    prov = {"created": datetime.now(timezone.utc).isoformat(timespec="seconds"), "environment": environment_versions(),
            "files": src.files, "command": command}
    page = html.render(title, sections, prov).encode("utf-8")
    doc = pdf.render(title, sections, prov) if write_pdf else None
    prev = check_output(out, paths)  # again: the inputs took a while to read
    make_dirs(out)
    write_bytes(out / REPORT_MANIFEST, _manifest("writing", sections, prov, {}))
    stale = [SCREENSHOT] + ([] if write_pdf else [PDF]) + list((prev or {}).get("files", {}))
    for name in stale:
        if name not in (INDEX, REPORT_MANIFEST) and "/" not in name:
            with contextlib.suppress(FileNotFoundError):
                (out / name).unlink()
    written = {INDEX: page} | ({PDF: doc} if doc is not None else {})
    for name, data in written.items():
        write_bytes(out / name, data)
    hashes = {name: hashlib.sha256(data).hexdigest() for name, data in written.items()}
    write_bytes(out / REPORT_MANIFEST, _manifest("complete", sections, prov, hashes))
    log.info("%s: %d sections, %d figures", out, len(sections), sum(len(s.figures) for s in sections))
    return ReportResult(out, [out / n for n in written] + [out / REPORT_MANIFEST], sections, src.files)


def add_screenshot_record(out: str | os.PathLike, screenshot: Path, loaded: int, total: int) -> None:
    """Record the browser check (figures loaded, screenshot) in the report's ``report.json``."""
    out = Path(out)
    doc = read_manifest(out)
    if doc is None:
        raise OutputError(f"{out}: not a lunarsim report (no {REPORT_MANIFEST})")
    doc["browser_check"] = {"figures_loaded": loaded, "figures_total": total, "screenshot": screenshot.name}
    doc.setdefault("files", {})[screenshot.name] = _sha256(screenshot)
    write_bytes(out / REPORT_MANIFEST, (json.dumps(doc, indent=1) + "\n").encode("utf-8"))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()
