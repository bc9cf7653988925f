"""The report's figures as a PDF: a title page with the provenance summary, then one page
per figure with its number and caption (matplotlib's ``PdfPages``, object API only)."""

from __future__ import annotations

import io
import textwrap
from typing import Any

from matplotlib.figure import Figure as MplFigure

from .model import Figure, Section

#: Page size [inch] (A4 portrait).
PAGE_IN = (8.27, 11.69)
#: Provenance lines that fit on the title page.
TITLE_LINES = 58


def _title_page(title: str, sections: list[Section], prov: dict[str, Any]) -> MplFigure:
    env = prov["environment"]
    lines = [f"made {prov['created']} by lunarsim {env.get('lunarsim', '?')}", "", "Inputs:"]
    for s in sections:
        lines.append(f"  {s.index}. [{s.kind}] {s.title}: {len(s.figures)} figures, {len(s.tables)} tables")
        lines += textwrap.wrap(str(s.path), 90, initial_indent="       ", subsequent_indent="       ")
        if s.seeds.get("root") is not None or s.seeds.get("sweep") is not None:
            lines.append(f"       seed {s.seeds.get('root', s.seeds.get('sweep'))}")
    lines += ["", "Environment: " + ", ".join(f"{k} {v}" for k, v in env.items())]
    lines = [w for ln in lines for w in (textwrap.wrap(ln, 95, subsequent_indent="    ") or [""])]
    files = prov["files"]
    lines += ["", f"Input files read: {len(files)} (SHA-256 of each in index.html); the first ones:"]
    room = max(TITLE_LINES - len(lines), 0)
    lines += [f"  {f.sha256[:16]}  {f.path.name}" for f in files[:room]]
    fig = MplFigure(figsize=PAGE_IN)
    fig.text(0.07, 0.95, title, fontsize=17, weight="bold", va="top")
    fig.text(0.07, 0.91, "\n".join(lines[:TITLE_LINES + 8]), fontsize=7.5, family="monospace", va="top")
    return fig


def _figure_page(fig: Figure, number: int) -> MplFigure:
    """A page with the figure at the top (full width, its aspect kept) and the caption under it."""
    page = MplFigure(figsize=PAGE_IN)
    img = None
    if fig.raster:
        import matplotlib.image as mpimg

        img = mpimg.imread(io.BytesIO(fig.data), format="jpeg" if fig.mime == "image/jpeg" else "png")
    w_in, h_in = PAGE_IN
    aspect = img.shape[0] / img.shape[1] if img is not None else 0.5
    height = min(0.9 * w_in * aspect / h_in, 0.8)  # axes height as a fraction of the page
    width = height * h_in / (aspect * w_in)
    top = 0.95
    ax = page.add_axes(((1 - width) / 2, top - height, width, height))
    ax.set_axis_off()
    if img is not None:
        ax.imshow(img, interpolation="antialiased", cmap="gray" if img.ndim == 2 else None)
    else:
        ax.text(0.5, 0.5, f"{fig.mime} figure: shown in index.html only", ha="center", va="center")
    caption = "\n".join(textwrap.wrap(f"Figure {number}. {fig.caption}", 100))
    page.text(0.07, top - height - 0.015, caption, fontsize=9, va="top")
    return page


def render(title: str, sections: list[Section], prov: dict[str, Any]) -> bytes:
    """The PDF bytes: the title page, then one page per figure in report order.

    A report with N figures has N + 1 pages.
    """
    from matplotlib.backends.backend_pdf import PdfPages

    buf = io.BytesIO()
    with PdfPages(buf, metadata={"Title": title, "Creator": "lunarsim report"}) as pdf:
        pdf.savefig(_title_page(title, sections, prov))
        n = 1
        for s in sections:
            for f in s.figures:
                pdf.savefig(_figure_page(f, n))
                n += 1
    return buf.getvalue()
