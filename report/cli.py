"""``lunarsim report DIR... -o REPORT``: a static HTML report and a PDF of its figures."""

from __future__ import annotations

import argparse
import logging
import shlex
import sys

from lunarsim.errors import BackendError

log = logging.getLogger(__name__)


def _report(args: argparse.Namespace) -> int:
    from .browser import check_in_browser
    from .build import INDEX, SCREENSHOT, add_screenshot_record, build_report

    res = build_report(args.dirs, args.output, title=args.title, max_rows=args.max_rows, write_pdf=not args.no_pdf,
                       command=shlex.join(["lunarsim", *sys.argv[1:]]))
    for s in res.sections:
        print(f"{s.index}. {s.kind:<8s} {s.path}: {len(s.figures)} figures, {len(s.tables)} tables")
    print(f"{res.path}: {res.n_figures} figures, {res.n_tables} tables, {len(res.inputs)} input files hashed")
    if args.check:
        chk = check_in_browser(res.path / INDEX, screenshot=res.path / SCREENSHOT)
        add_screenshot_record(res.path, chk.screenshot, chk.loaded, chk.total)
        print(f"browser check: {chk.loaded} of {chk.total} figures loaded; screenshot {chk.screenshot}")
        if not chk.ok:
            raise BackendError(f"{res.path / INDEX}: only {chk.loaded} of {chk.total} figures loaded in the browser")
    print("wrote " + ", ".join(str(p) for p in res.files))
    return 0


def add_parsers(sub) -> None:
    p = sub.add_parser("report", help="static HTML report (+ PDF of the figures) from result folders")
    p.add_argument("dirs", metavar="DIR", nargs="+",
                   help="result folders: datasets, sweeps, score / terrain / sensor results, or any folder "
                   "with figures (*.png, *.svg) and tables (*.csv)")
    p.add_argument("-o", "--output", required=True, metavar="REPORT",
                   help="report folder (new, empty, or a previous report: it is replaced)")
    p.add_argument("--title", default=None, help="report title")
    p.add_argument("--max-rows", type=int, default=30, metavar="N", help="rows shown of each CSV table (default 30)")
    p.add_argument("--no-pdf", action="store_true", help="write index.html only")
    p.add_argument("--check", action="store_true",
                   help="open the page in headless Chromium, check that every figure loaded, keep screenshot.png")
    p.set_defaults(func=_report)
