"""Options and conventions shared by every ``lt-*`` command.

Each tool module defines ``build_parser() -> argparse.ArgumentParser`` (via :func:`make_parser`)
and ``main(argv) -> int``; ``run()`` is the console-script entry point. :func:`run_tool`
applies the shared behaviour:

* ``-v/--verbose`` (repeatable) and ``-q/--quiet``; progress bars on stderr.
* ``--config FILE``: a TOML file whose keys are the tool's long option names (``out_dir`` or
  ``out-dir``), at top level or under a table named after the tool (``[transfer]``); options
  given on the command line win.
* ``--overwrite``: without it an existing output is never replaced.
* Errors: any :class:`toolkit.errors.ToolkitError` prints ``error: <where>: <what>; <fix>`` on
  stderr and exits 2; an unexpected exception prints one line naming it and exits 1 (``-vv``
  shows the traceback).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Callable, Sequence

from toolkit import __version__
from toolkit.errors import InputError, ToolkitError
from toolkit.io.textfiles import load_toml
from toolkit.progress import set_verbosity

EXIT_OK, EXIT_FAILURE, EXIT_BAD_INPUT = 0, 1, 2


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # argparse's own usage errors are bad input too: exit 2, one line
        print(f"error: {self.prog}: {message}; see {self.prog} --help", file=sys.stderr)
        raise SystemExit(EXIT_BAD_INPUT)


def make_parser(prog: str, description: str, overwrite: bool = True) -> argparse.ArgumentParser:
    parser = _Parser(prog=prog, description=description,
                     formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    parser.add_argument("--version", action="version", version=f"%(prog)s {__version__}")
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more output (-vv: debug, tracebacks)")
    parser.add_argument("-q", "--quiet", action="store_true", help="errors only, no progress bars")
    parser.add_argument("--config", type=Path, default=None,
                        help="TOML file of option defaults (keys = long option names)")
    if overwrite:
        parser.add_argument("--overwrite", action="store_true", help="replace existing outputs")
    return parser


def _config_defaults(parser: argparse.ArgumentParser, path: Path, section: str) -> dict:
    data = load_toml(path, "config file", "check the --config path")
    table = dict(data.get(section, {})) if isinstance(data.get(section), dict) else {}
    for key, value in data.items():
        if not isinstance(value, dict):
            table.setdefault(key, value)
    dests = {a.dest: a for a in parser._actions}
    out = {}
    for key, value in table.items():
        dest = key.replace("-", "_")
        if dest not in dests or dest in ("help", "config", "version"):
            raise InputError(f"{path}: {key}", "unknown option for this tool",
                             f"use one of {', '.join(sorted(d for d in dests if d not in ('help', 'version', 'config')))}")
        action = dests[dest]
        if action.type is not None and not isinstance(value, (list, bool)):
            value = action.type(value)
        out[dest] = value
    return out


def parse(parser: argparse.ArgumentParser, argv: Sequence[str] | None, section: str) -> argparse.Namespace:
    argv = list(sys.argv[1:] if argv is None else argv)
    pre = argparse.ArgumentParser(add_help=False)
    pre.add_argument("--config", type=Path, default=None)
    known, _ = pre.parse_known_args(argv)
    if known.config is not None:
        given = _config_defaults(parser, known.config, section)
        parser.set_defaults(**given)
        # Required options may come from the config file.
        for action in parser._actions:
            if action.required and action.dest in given:
                action.required = False
    return parser.parse_args(argv)


def run_tool(main: Callable[[argparse.Namespace], int], parser: argparse.ArgumentParser,
             argv: Sequence[str] | None, section: str) -> int:
    """Parse, set verbosity, call ``main(args)``; turn toolkit errors into one line and exit 2."""
    verbose = 0
    try:
        args = parse(parser, argv, section)
        verbose = -1 if args.quiet else args.verbose
        set_verbosity(verbose)
        return int(main(args) or 0)
    except ToolkitError as exc:
        line = exc.line() if hasattr(exc, "line") else str(exc)
        print(f"error: {line}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except KeyboardInterrupt:
        print("error: interrupted; outputs already finished are kept, rerun to complete", file=sys.stderr)
        return 130
    except SystemExit as exc:
        return int(exc.code or 0) if isinstance(exc.code, int) else EXIT_BAD_INPUT
    except Exception as exc:  # a bug of ours, not the user's input
        if verbose >= 2:
            raise
        print(f"error: internal error {type(exc).__name__}: {exc}; rerun with -vv and report it", file=sys.stderr)
        return EXIT_FAILURE


def add_execution_options(parser: argparse.ArgumentParser) -> None:
    """``--scheduler`` / ``--workers`` for stages that run on Dask (see toolkit.parallel)."""
    group = parser.add_argument_group("execution")
    group.add_argument("--scheduler", default="auto",
                       help="'auto' (in-process for 1 worker, else an embedded LocalCluster), 'sync', 'local', "
                            "or the address of an existing Dask scheduler (tcp://host:8786)")
    group.add_argument("--workers", type=int, default=1, help="worker processes for an embedded cluster")
