"""What a report is made of: sections of facts, tables and figures, and their provenance.

The recognisers (:mod:`lunarsim.report.kinds`) turn a result folder into a :class:`Section`;
the writers (:mod:`lunarsim.report.html`, :mod:`lunarsim.report.pdf`) only read these
objects, so both outputs show the same content.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

#: Image types a figure may have, by file suffix, with their MIME types.
FIGURE_TYPES: dict[str, str] = {".png": "image/png", ".svg": "image/svg+xml", ".jpg": "image/jpeg",
                                ".jpeg": "image/jpeg"}


@dataclass(frozen=True)
class Figure:
    """One figure of a report.

    Attributes
    ----------
    caption : str
        Caption shown under the figure (HTML) and on its page (PDF).
    data : bytes
        The encoded image (PNG, SVG or JPEG).
    mime : str
        Its MIME type, one of :data:`FIGURE_TYPES`.
    source : str or None
        The file it was read from, relative to its input folder; None when the report drew it.
    """

    caption: str
    data: bytes
    mime: str = "image/png"
    source: str | None = None

    @property
    def raster(self) -> bool:
        """Whether the PDF can show it (PNG or JPEG; SVG is shown in the HTML only)."""
        return self.mime in ("image/png", "image/jpeg")


@dataclass(frozen=True)
class Table:
    """A table: a title, column names and rows of cells (already formatted as text).

    Attributes
    ----------
    title : str
        Caption of the table.
    columns : list of str
        Column names.
    rows : list of list of str
        Cells, one list per row, ``len(columns)`` each.
    total_rows : int
        Rows of the source table (more than ``len(rows)`` when it was cut short).
    source : str or None
        The file it was read from, relative to its input folder.
    collapsible : bool
        Whether a long table may be shown collapsed (False for the key results).
    """

    title: str
    columns: list[str]
    rows: list[list[str]]
    total_rows: int = -1
    source: str | None = None
    collapsible: bool = True

    @property
    def truncated(self) -> bool:
        return self.total_rows > len(self.rows)


@dataclass(frozen=True)
class InputFile:
    """A file the report read, with its size and SHA-256 (of the bytes read)."""

    path: Path
    bytes: int
    sha256: str


@dataclass
class Section:
    """The report's view of one input folder.

    Attributes
    ----------
    kind : str
        ``dataset``, ``sweep``, ``score``, ``terrain``, ``sensor`` or ``results`` (generic).
    title : str
        Section heading.
    path : Path
        The input folder (absolute).
    facts : list of (str, str)
        Key / value summary shown first.
    tables, figures : list
        :class:`Table` and :class:`Figure` objects in the order shown.
    scenario : dict or None
        Resolved scenario (provenance).
    versions : dict
        Package versions recorded by the producer of the folder.
    seeds : dict
        Seeds recorded by the producer (``root`` and whatever else it lists).
    notes : list of str
        Anything the reader should know (files skipped, tables cut short).
    figures_first : bool
        Show the figures before the tables (pictures are the point of the section).
    index : int
        Position in the report (1-based), set by the builder.
    """

    kind: str
    title: str
    path: Path
    facts: list[tuple[str, str]] = field(default_factory=list)
    tables: list[Table] = field(default_factory=list)
    figures: list[Figure] = field(default_factory=list)
    scenario: dict[str, Any] | None = None
    versions: dict[str, str] = field(default_factory=dict)
    seeds: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    figures_first: bool = False
    index: int = 0

    @property
    def anchor(self) -> str:
        """HTML id of the section."""
        return f"s{self.index}"
