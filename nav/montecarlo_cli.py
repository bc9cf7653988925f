"""``lunarsim montecarlo SCENARIO -o DIR --runs N``: behavioural Monte Carlo of the navigation
filter (:mod:`lunarsim.nav.montecarlo`)."""

from __future__ import annotations

import argparse
import logging

from lunarsim.errors import InputError

log = logging.getLogger(__name__)


def _montecarlo(args: argparse.Namespace) -> int:
    from lunarsim.config import load_scenario

    from .behaviour import fit_models
    from .montecarlo import COMPARE, SUITES, run_comparison, run_study

    sc = load_scenario(args.config, args.sets)
    cfg = sc.nav.montecarlo
    upd = {}
    if args.runs is not None:
        if args.runs < 1:
            raise InputError(f"--runs = {args.runs!r}: expected an integer >= 1")
        upd["runs"] = args.runs
    if args.strategy is not None:
        upd["strategy"] = args.strategy
    if args.suite is not None:
        if args.suite not in SUITES:
            raise InputError(f"--suite = {args.suite!r}: expected one of {tuple(SUITES)}")
        upd["suite"] = args.suite
    if args.workers is not None and args.workers < 1:
        raise InputError(f"--workers = {args.workers!r}: expected an integer >= 1")
    fit_report = None
    if args.fit:
        beh, fit_report = fit_models(args.fit, cfg.behaviour)
        upd["behaviour"] = beh
    cfg = cfg.model_copy(update=upd)
    workers = args.workers or 1
    if args.compare:
        if args.compare not in COMPARE:
            raise InputError(f"--compare = {args.compare!r}: expected one of {COMPARE}")
        out = run_comparison(sc, cfg, args.output, args.compare, workers=workers, fit_report=fit_report,
                             figures=not args.no_figures, scheduler=args.scheduler)
        for s in out:
            _report(s)
        print(f"comparison: {args.output}/comparison.csv")
        return 0
    _report(run_study(sc, cfg, args.output, workers=workers, fit_report=fit_report, figures=not args.no_figures,
                      scheduler=args.scheduler, cache_dir=None if args.no_cache else _cache_dir(args.cache_dir)))
    print(f"results: {args.output}")
    return 0


def _cache_dir(arg: str | None):
    """--cache-dir, else $LUNARSIM_CACHE_DIR, else $XDG_CACHE_HOME/lunarsim (~/.cache/lunarsim)."""
    import os
    from pathlib import Path

    if arg:
        return Path(arg)
    if os.environ.get("LUNARSIM_CACHE_DIR"):
        return Path(os.environ["LUNARSIM_CACHE_DIR"])
    return Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "lunarsim"


def _report(s: dict) -> None:
    p, v = s["final_pos_site"], s["final_vel_site"]
    print(f"{s['strategy']:>16s} / {s['suite']:<12s} {s['runs']:4d} runs: touchdown position 3-sigma "
          f"{p['three_sigma_3d_m']:.3g} m, velocity {v['three_sigma_3d_m_s']:.3g} m/s; NEES inside bounds "
          f"pos {s['nees_position']['inside_fraction']:.2f} vel {s['nees_velocity']['inside_fraction']:.2f} "
          f"att {s['nees_attitude']['inside_fraction']:.2f}")


def add_parsers(sub) -> None:
    from .montecarlo import STRATEGIES, SUITES

    p = sub.add_parser(
        "montecarlo", help="behavioural Monte Carlo of the navigation filter (error tables, NEES, TUM, figures)",
        description="Run N filter runs on behavioural measurements of the scenario's trajectory (dispersed initial "
        "state, per-run seeds), score them and write runs.csv, series.csv, envelopes.csv, summary.json, tum/ and "
        "figures/ into DIR. Settings: the scenario's nav.montecarlo section (--set nav.montecarlo.start=pdi ...). "
        "Re-running the same command resumes; a folder of another study is refused.")
    p.add_argument("config", metavar="SCENARIO", help="scenario YAML file")
    p.add_argument("-o", "--output", required=True, metavar="DIR", help="results directory")
    p.add_argument("--runs", type=int, default=None, metavar="N", help="number of runs (default nav.montecarlo.runs)")
    p.add_argument("--workers", type=int, default=None, metavar="W", help="processes (default 1)")
    p.add_argument("--scheduler", metavar="ADDR", default=None,
                   help="Dask: 'local' starts a LocalCluster of --workers processes; tcp://host:port uses an "
                   "existing cluster. Default: a local process pool. Results do not depend on it")
    p.add_argument("--strategy", choices=list(STRATEGIES), default=None,
                   help="fusion strategy: crater tight / loose / none, relative mode (default nav.montecarlo.strategy)")
    p.add_argument("--suite", default=None, metavar="|".join(SUITES),
                   help="sensor suite (default nav.montecarlo.suite = full)")
    p.add_argument("--compare", default=None, metavar="strategies|suites",
                   help="run every strategy (or suite) into DIR/<name> and write DIR/comparison.csv + figure")
    p.add_argument("--fit", nargs="+", default=None, metavar="DIR",
                   help="refit the behavioural models from scored results (lunarsim score / sweep folders)")
    p.add_argument("--set", dest="sets", action="append", default=[], metavar="PATH=VALUE",
                   help="override a scenario field, e.g. --set nav.montecarlo.behaviour.false_match.rate=0.1")
    p.add_argument("--no-figures", action="store_true", help="tables only")
    p.add_argument("--cache-dir", default=None, metavar="DIR",
                   help="cache of study contexts (truth trajectory, behavioural scene), keyed by the scenario, the "
                   "study settings and the lunarsim code (default $LUNARSIM_CACHE_DIR or ~/.cache/lunarsim)")
    p.add_argument("--no-cache", action="store_true", help="build the study context without the cache")
    p.set_defaults(func=_montecarlo)
