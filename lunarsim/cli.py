"""The ``lunarsim`` command line: a thin layer over the library.

Each package contributes its subcommands through a module with ``add_parsers(subparsers)``
(listed in :data:`COMMAND_MODULES`); a subcommand sets ``func(args) -> int``. Any
:class:`~lunarsim.errors.LunarsimError` becomes one message on stderr and exit status 2;
``--debug`` shows the traceback instead.
"""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import sys

from .errors import ConfigError, Interrupted, LunarsimError

#: Modules that add subcommands (each defines ``add_parsers(subparsers)``).
COMMAND_MODULES: tuple[str, ...] = (
    "lunarsim.cli_config",
    "lunarsim.render.cli",
    "lunarsim.render.sensor_cli",
    "lunarsim.nav.cli",
    "lunarsim.nav.montecarlo_cli",
    "lunarsim.nav.tracking_cli",
    "lunarsim.nav.navigate_cli",
    "lunarsim.datasets.cli",
    "lunarsim.terrain.cli",
    "lunarsim.server.cli",
    "lunarsim.report.cli",
)

EXIT_USAGE = 2
EXIT_INTERRUPTED = 130


class _Parser(argparse.ArgumentParser):
    """argparse that raises instead of exiting, so usage errors share the error path."""

    def error(self, message: str):  # noqa: D401 - argparse API
        raise ConfigError(f"{self.prog}: {message}")


def add_scenario_arguments(p: argparse.ArgumentParser, *, config_required: bool = True) -> None:
    """The CONFIG positional and repeatable ``--set PATH=VALUE`` shared by subcommands."""
    if config_required:
        p.add_argument("config", metavar="CONFIG", help="scenario YAML file")
    else:
        p.add_argument("config", metavar="CONFIG", nargs="?", default=None, help="scenario YAML")
    p.add_argument(
        "--set",
        dest="sets",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="override a field, e.g. --set camera.fov_deg=45 (repeatable)",
    )


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(
        prog="lunarsim",
        description="Procedural lunar scenes, physically based images and labelled datasets "
        "for vision-based navigation.",
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more logging")
    from . import __version__

    parser.add_argument("--version", action="version", version=f"lunarsim {__version__}")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)
    for name in COMMAND_MODULES:
        importlib.import_module(name).add_parsers(sub)
    return parser


def print_json(obj) -> None:
    print(json.dumps(obj, indent=2, sort_keys=False))


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    debug = "--debug" in argv
    try:
        parser = build_parser()
        args = parser.parse_args(argv)
        logging.basicConfig(
            level=logging.WARNING - 10 * min(args.verbose, 2),
            format="%(levelname)s %(name)s: %(message)s",
        )
        if not getattr(args, "func", None):
            parser.print_help()
            return EXIT_USAGE
        return int(args.func(args) or 0)
    except Interrupted as e:
        print(f"lunarsim: {e}", file=sys.stderr)
        return EXIT_INTERRUPTED
    except LunarsimError as e:
        if debug:
            raise
        print(f"lunarsim: error: {e}", file=sys.stderr)
        return EXIT_USAGE
    except MemoryError:
        if debug:
            raise
        print(
            "lunarsim: error: out of memory; ask for less at once (a smaller patch or image, "
            "fewer --workers, output.patches.max_cells); --debug shows where",
            file=sys.stderr,
        )
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("lunarsim: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
