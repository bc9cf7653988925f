"""The report as one self-contained static HTML page.

Images are embedded as base64 ``data:`` URIs and the style sheet is inline: the page opens
from disk with no server and no network. A small inline script counts, once the page has
loaded, the images that decoded (``complete`` and ``naturalWidth > 0``) and writes the count
into ``<body data-figures-loaded=... data-figures-total=...>`` and the page title, which a
headless browser can read back (:mod:`lunarsim.report.browser`).
"""

from __future__ import annotations

import base64
import json
from html import escape
from typing import Any

from .model import Figure, Section, Table

CSS = """
body{font-family:-apple-system,"Segoe UI",Helvetica,Arial,sans-serif;margin:0 auto;max-width:1180px;
padding:0 24px 48px;color:#1d232a;line-height:1.45}
h1{border-bottom:3px solid #345;padding-bottom:6px}
h2{border-bottom:1px solid #bbb;margin-top:2.2em;padding-bottom:3px}
h2 .kind{font-size:60%;background:#345;color:#fff;border-radius:4px;padding:2px 7px;margin-right:8px;
vertical-align:middle;text-transform:uppercase}
table{border-collapse:collapse;font-size:12.5px;margin:4px 0 14px}
th,td{border:1px solid #ccd;padding:2px 7px;text-align:left;vertical-align:top}
th{background:#e8edf3} tr:nth-child(even) td{background:#f6f8fa}
td.num{text-align:right;font-variant-numeric:tabular-nums}
.tablewrap{overflow-x:auto;max-width:100%}
summary{cursor:pointer;font-weight:600;margin:6px 0}
caption{text-align:left;font-weight:600;padding:4px 0;caption-side:top}
figure{margin:18px 0;padding:8px;border:1px solid #dde;background:#fafbfc;display:inline-block;max-width:100%;
box-sizing:border-box}
figure img{max-width:100%;height:auto;display:block}
figcaption{font-size:13px;margin-top:5px}
.note{color:#666;font-size:12px}
pre{background:#f4f6f8;padding:8px;overflow-x:auto;font-size:11.5px;max-height:480px}
code,.hash{font-family:ui-monospace,Menlo,Consolas,monospace;font-size:11.5px}
nav ol{columns:2}
"""

SCRIPT = """
window.addEventListener('load', function () {
  var imgs = document.images, ok = 0;
  for (var i = 0; i < imgs.length; i++) {
    if (imgs[i].complete && imgs[i].naturalWidth > 0) { ok++; } else { imgs[i].setAttribute('data-broken', '1'); }
  }
  document.body.setAttribute('data-figures-loaded', String(ok));
  document.body.setAttribute('data-figures-total', String(imgs.length));
  document.title = document.title + ' [figures ' + ok + '/' + imgs.length + ']';
});
"""


#: Tables with more rows than this are shown collapsed (``<details>``), a click away.
COLLAPSE_ROWS = 25


def data_uri(fig: Figure) -> str:
    """The figure as a ``data:`` URI."""
    return f"data:{fig.mime};base64,{base64.b64encode(fig.data).decode('ascii')}"


def _is_num(s: str) -> bool:
    try:
        float(s)
    except ValueError:
        return False
    return True


def table_html(t: Table, *, header: bool = True, cell_class: str = "") -> str:
    """One :class:`Table` as an HTML table (numbers right-aligned)."""
    head = "<tr>" + "".join(f"<th>{escape(c)}</th>" for c in t.columns) + "</tr>" if header else ""
    extra = f" {cell_class}" if cell_class else ""
    body = "\n".join("<tr>" + "".join(f'<td class="{"num" if _is_num(c) else ""}{extra}">{escape(c)}</td>'
                                      for c in row) + "</tr>" for row in t.rows)
    more = (f'<p class="note">showing {len(t.rows)} of {t.total_rows} rows of {escape(t.source or t.title)}</p>'
            if t.truncated else "")
    table = (f'<div class="tablewrap"><table><caption>{escape(t.title)}</caption>\n{head}\n{body}\n'
             f"</table></div>{more}")
    if len(t.rows) <= COLLAPSE_ROWS or not t.collapsible:
        return table
    return f"<details><summary>{escape(t.title)}: {len(t.rows)} rows</summary>{table}</details>"


def figure_html(fig: Figure, number: int) -> str:
    """One :class:`Figure` with its numbered caption."""
    alt = escape(fig.caption, quote=True)
    return (f'<figure id="fig{number}"><img src="{data_uri(fig)}" alt="{alt}">'
            f"<figcaption><b>Figure {number}.</b> {escape(fig.caption)}</figcaption></figure>")


def section_html(sec: Section, first_figure: int) -> str:
    """One input folder's section; figures are numbered from ``first_figure``."""
    parts = [f'<section id="{sec.anchor}"><h2><span class="kind">{escape(sec.kind)}</span>'
             f"{sec.index}. {escape(sec.title)}</h2>"]
    if sec.facts:
        parts.append(table_html(Table("Summary", ["", ""], [[k, v] for k, v in sec.facts]), header=False))
    parts += [f'<p class="note">{escape(n)}</p>' for n in sec.notes]
    tables = [table_html(t) for t in sec.tables]
    figures = [figure_html(f, first_figure + i) for i, f in enumerate(sec.figures)]
    parts += figures + tables if sec.figures_first else tables + figures
    parts.append("</section>")
    return "\n".join(parts)


def provenance_html(sections: list[Section], prov: dict[str, Any]) -> str:
    """Resolved scenarios (collapsible), package versions, seeds and the SHA-256 of every input."""
    parts = ['<section id="provenance"><h2>Provenance</h2>',
             f"<p>Report made {escape(prov['created'])} by lunarsim {escape(prov['environment'].get('lunarsim', '?'))}"
             f" with <code>{escape(prov.get('command', ''))}</code>.</p>"]
    env = prov["environment"]
    names = sorted(set(env) | {k for s in sections for k in s.versions})
    rows = [[n, env.get(n, "")] + [s.versions.get(n, "") for s in sections] for n in names]
    parts.append(table_html(Table("Package versions: this environment and as recorded by each input",
                                  ["package", "report environment", *[f"{s.index}. {s.kind}" for s in sections]],
                                  rows)))
    seed_rows = [[f"{s.index}. {s.title}", k, json.dumps(v) if isinstance(v, (dict, list)) else str(v)]
                 for s in sections for k, v in s.seeds.items()]
    parts.append(table_html(Table("Seeds", ["input", "name", "value"], seed_rows or [["-", "-", "none recorded"]])))
    for s in sections:
        if s.scenario:
            parts.append(f"<details><summary>Resolved scenario of {s.index}. {escape(s.title)}</summary>"
                         f"<pre>{escape(json.dumps(s.scenario, indent=2, sort_keys=True, default=str))}</pre>"
                         "</details>")
    files = prov["files"]
    parts.append(table_html(Table(f"Input files read ({len(files)}), SHA-256 of their bytes",
                                  ["file", "bytes", "sha256"],
                                  [[str(f.path), str(f.bytes), f.sha256] for f in files], collapsible=False),
                            cell_class="hash"))
    parts.append("</section>")
    return "\n".join(parts)


def render(title: str, sections: list[Section], prov: dict[str, Any]) -> str:
    """The whole page.

    Parameters
    ----------
    title : str
        Page title and heading.
    sections : list of Section
        One per input folder, in order, with ``index`` set (1-based).
    prov : dict
        ``created`` (ISO time), ``environment`` ({package: version}), ``files`` (list of
        :class:`~lunarsim.report.model.InputFile`) and ``command``.
    """
    toc = "".join(f'<li><a href="#{s.anchor}">{escape(s.title)}</a> <span class="note">({escape(s.kind)}: '
                  f"{escape(str(s.path))})</span></li>" for s in sections)
    body, n = [], 1
    for s in sections:
        body.append(section_html(s, n))
        n += len(s.figures)
    return (f'<!DOCTYPE html>\n<html lang="en"><head><meta charset="utf-8">\n'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">\n'
            f'<meta name="generator" content="lunarsim report">\n<title>{escape(title)}</title>\n'
            f"<style>{CSS}</style>\n<script>{SCRIPT}</script>\n</head>\n<body>\n"
            f"<h1>{escape(title)}</h1>\n<p class=\"note\">{len(sections)} inputs, {n - 1} figures; made "
            f"{escape(prov['created'])}</p>\n"
            f'<nav><h3>Contents</h3><ol>{toc}<li><a href="#provenance">Provenance</a></li></ol></nav>\n'
            + "\n".join(body) + "\n" + provenance_html(sections, prov) + "\n</body></html>\n")
