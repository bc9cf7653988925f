"""Reading the input folders: every byte the report uses goes through one :class:`Sources`,
which records the SHA-256 of what it read (the provenance table lists exactly those files).

Only plain files are read (JSON, CSV, PNG/SVG/JPEG, 16-bit PNG / TIFF frames); nothing is
imported from the packages that wrote them.
"""

from __future__ import annotations

import csv
import hashlib
import io
import json
import math
from pathlib import Path
from typing import Any

import numpy as np

from lunarsim.errors import InputError

from .model import InputFile, Table

#: Rows of a CSV table shown in a report (the rest is counted, not shown).
MAX_ROWS = 30
#: Columns of a CSV table shown in a report.
MAX_COLUMNS = 40


class Sources:
    """Reads the files of the input folders and remembers each one's size and SHA-256.

    Parameters
    ----------
    max_rows : int
        Rows of a CSV table kept for display.
    """

    def __init__(self, *, max_rows: int = MAX_ROWS):
        self.max_rows = max_rows
        self._files: dict[Path, InputFile] = {}

    @property
    def files(self) -> list[InputFile]:
        """Every file read so far, in the order first read."""
        return list(self._files.values())

    def read_bytes(self, path: str | Path) -> bytes:
        """The content of ``path`` (recorded with its SHA-256)."""
        path = Path(path).absolute()
        try:
            data = path.read_bytes()
        except OSError as e:
            raise InputError(f"{path}: cannot read ({e.strerror or e})") from None
        self._files[path] = InputFile(path, len(data), hashlib.sha256(data).hexdigest())
        return data

    def read_json(self, path: str | Path) -> Any:
        """A JSON document; :class:`InputError` naming the file if it is not valid JSON."""
        data = self.read_bytes(path)
        try:
            return json.loads(data.decode("utf-8"))
        except (UnicodeDecodeError, ValueError) as e:
            raise InputError(f"{path}: not valid JSON ({e})") from None

    def read_csv(self, path: str | Path) -> tuple[list[str], list[dict[str, str]]]:
        """Column names and all rows of a CSV file (cells as text)."""
        text = self.read_bytes(path).decode("utf-8", errors="replace")
        reader = csv.DictReader(io.StringIO(text))
        rows = list(reader)
        return list(reader.fieldnames or []), rows

    def csv_table(self, path: Path, root: Path, *, title: str | None = None,
                  max_rows: int | None = None) -> Table:
        """A CSV file as a :class:`Table` (the first ``max_rows`` rows, numbers shortened)."""
        columns, rows = self.read_csv(path)
        limit = self.max_rows if max_rows is None else max_rows
        shown = columns[:MAX_COLUMNS]
        cells = [[fmt_cell(r.get(c, "")) for c in shown] for r in rows[:limit]]
        rel = relative(path, root)
        return Table(title or rel, shown, cells, total_rows=len(rows), source=rel)

    def read_image(self, path: str | Path) -> np.ndarray:
        """A frame as a 2-D float array (PNG of any depth, TIFF; colour averaged to gray)."""
        path = Path(path)
        data = self.read_bytes(path)
        try:
            if path.suffix.lower() in (".tif", ".tiff"):
                import tifffile

                img = np.asarray(tifffile.imread(io.BytesIO(data)), dtype=np.float64)
            else:
                import matplotlib.image as mpimg

                img = np.asarray(mpimg.imread(io.BytesIO(data), format=path.suffix.lstrip(".") or None),
                                 dtype=np.float64)
        except Exception as e:  # noqa: BLE001 - any decoder failure is bad input
            raise InputError(f"{path}: cannot read as an image ({e})") from None
        if img.ndim == 3:
            img = img[..., :3].mean(axis=-1)
        return img


def relative(path: Path, root: Path) -> str:
    """``path`` relative to ``root`` (POSIX separators), or absolute when outside it."""
    try:
        return Path(path).relative_to(root).as_posix()
    except ValueError:
        return str(path)


def fmt_cell(v: Any) -> str:
    """A table cell as text: floats to 4 significant digits, the rest unchanged."""
    if isinstance(v, bool) or v is None:
        return "" if v is None else str(v)
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        return f"{v:.4g}" if math.isfinite(v) else str(v)
    if isinstance(v, dict):
        return ", ".join(f"{k}={fmt_cell(x)}" for k, x in v.items())
    if isinstance(v, (list, tuple)):
        return ", ".join(fmt_cell(x) for x in v)
    s = str(v)
    if not s or s.lstrip("+-").isdigit():
        return s
    try:
        x = float(s)
    except ValueError:
        return s
    return f"{x:.4g}" if math.isfinite(x) else s


def flatten(doc: Any, prefix: str = "", *, limit: int = 200) -> list[tuple[str, str]]:
    """Scalar leaves of a JSON document as ``(dotted.key, text)`` pairs (at most ``limit``).

    Short lists of scalars are shown inline, longer ones as ``[N values]``.
    """
    out: list[tuple[str, str]] = []

    def walk(v: Any, key: str) -> None:
        if len(out) >= limit:
            return
        if isinstance(v, dict):
            for k, x in v.items():
                walk(x, f"{key}.{k}" if key else str(k))
        elif isinstance(v, list):
            if all(not isinstance(x, (dict, list)) for x in v):
                out.append((key, ", ".join(fmt_cell(x) for x in v) if len(v) <= 8 else f"[{len(v)} values]"))
            else:
                for i, x in enumerate(v[:20]):
                    walk(x, f"{key}[{i}]")
        else:
            out.append((key, fmt_cell(v)))

    walk(doc, prefix)
    return out
