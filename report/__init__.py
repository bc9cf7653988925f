"""lunarsim.report: a self-contained static HTML report (and a PDF of its figures) from result
folders: datasets, sweeps, scores, terrain analyses, sensor characterisations and any folder
of figures and CSV tables (Monte Carlo, navigation, tracking).

It reads the folders through their files only and imports no renderer::

    from lunarsim.report import build_report
    res = build_report(["out/demo", "sweeps/sun"], "report")   # report/index.html, report.pdf

``lunarsim report DIR... -o REPORT`` is the command line; ``--check`` opens the page in
headless Chromium (:func:`check_in_browser`), checks that every figure loaded and keeps
``screenshot.png``.
"""

from __future__ import annotations

from .browser import BrowserCheck, check_in_browser, find_browser
from .build import REPORT_FORMAT, ReportResult, build_report
from .kinds import ACCEPTED, read_section, recognise

__all__ = ["ACCEPTED", "BrowserCheck", "REPORT_FORMAT", "ReportResult", "build_report", "check_in_browser",
           "find_browser", "read_section", "recognise"]
