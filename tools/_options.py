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


class _HelpFormatter(argparse.ArgumentDefaultsHelpFormatter):
    """Each option's default once, from the options dataclass: appended as "(default: X)" unless
    it says nothing (None, an empty value, a flag's False) or the help text already explains it."""

    def _get_help_string(self, action):
        text = action.help or ""
        if (action.default in (None, False, "", (), []) or action.default is argparse.SUPPRESS
                or "default" in text or "%(default)" in text):
            return text
        return super()._get_help_string(action)


def make_parser(prog: str, description: str, overwrite: bool = True) -> argparse.ArgumentParser:
    parser = _Parser(prog=prog, description=description, formatter_class=_HelpFormatter)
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
        out[dest] = _config_value(dests[dest], value, f"{path}: {key}")
    return out


def _config_value(action: argparse.Action, value, where: str):
    """A config file value as the option's type; a wrong type is bad input (exit 2), never a crash."""
    flag = isinstance(action, (argparse._StoreTrueAction, argparse._StoreFalseAction))
    if flag:
        if not isinstance(value, bool):
            raise InputError(where, f"expected true or false, got {value!r}", "write true or false (no quotes)")
        return value
    if isinstance(value, bool) and action.type in (int, float):
        raise InputError(where, f"expected a number, got {value!r}", "write a number (true/false are not numbers)")
    if isinstance(value, dict) or (isinstance(value, list) and action.nargs in (None, "?")
                                   and not isinstance(action, argparse._AppendAction)):
        raise InputError(where, f"expected one value, got {value!r}", f"see {action.option_strings[0] if action.option_strings else 'the'} option in --help")
    if action.type is not None and not isinstance(value, (list, bool)):
        try:
            value = action.type(value)
        except (TypeError, ValueError, argparse.ArgumentTypeError, InputError) as exc:
            what = exc.what if isinstance(exc, InputError) else f"{value!r} is not a valid {getattr(action.type, '__name__', 'value')}"
            raise InputError(where, what, f"give a value like the default ({action.default!r}); see --help") from None
    if action.choices is not None:
        values = value if isinstance(value, list) else [value]
        bad = [v for v in values if v not in action.choices]
        if bad:
            raise InputError(where, f"{bad[0]!r} is not one of {', '.join(map(str, action.choices))}",
                             "use one of the listed values")
    return value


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
    return _resolve_old_spellings(parser, parser.parse_args(argv))


def add_old_spelling(container, flag: str, new_dest: str, **kwargs) -> None:
    """A hidden option ``flag`` that is the old name of the option stored in ``new_dest``
    (``--voxel`` for ``--voxel-size``): old scripts and ``--config`` files keep working, ``--help``
    shows one name. The value moves to ``new_dest`` after parsing (an explicitly given new name wins)."""
    action = container.add_argument(flag, dest=flag.lstrip("-").replace("-", "_"), default=argparse.SUPPRESS,
                                    help=argparse.SUPPRESS, **kwargs)
    action.old_spelling_of = new_dest


def _resolve_old_spellings(parser: argparse.ArgumentParser, args: argparse.Namespace) -> argparse.Namespace:
    for action in parser._actions:
        new = getattr(action, "old_spelling_of", None)
        if new is None or not hasattr(args, action.dest):
            continue
        old_value = getattr(args, action.dest)
        delattr(args, action.dest)
        if getattr(args, new, None) == parser.get_default(new):     # the new name was not given
            setattr(args, new, old_value)
    return args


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
    except OSError as exc:
        known = _os_error_line(exc)
        if known is None:
            if verbose >= 2:
                raise
            print(f"error: internal error {type(exc).__name__}: {exc}; rerun with -vv and report it", file=sys.stderr)
            return EXIT_FAILURE
        print(f"error: {known}", file=sys.stderr)
        return EXIT_BAD_INPUT
    except MemoryError:
        print("error: memory: the input needs more memory than this machine has; use smaller sizes or chunks "
              "(--chunk-size), or a machine with more memory", file=sys.stderr)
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


def _os_error_line(exc: OSError) -> str | None:
    """One line for the operating-system errors a user can cause or fix (disk full, read-only, ...)."""
    import errno
    where = exc.filename or "output"
    fixes = {
        errno.ENOSPC: ("no space left on the device", "free space or choose an output on another disk, then rerun"),
        errno.EDQUOT: ("disk quota exceeded", "free space or raise the quota, then rerun"),
        errno.EROFS: ("read-only file system", "choose an output directory on a writable file system"),
        errno.EACCES: ("permission denied", "choose a path you can write to, or fix its permissions"),
        errno.EPERM: ("operation not permitted", "choose a path you can write to, or fix its permissions"),
        errno.ELOOP: ("too many levels of symbolic links (a symlink loop)", "replace the link by the real file"),
        errno.ENAMETOOLONG: ("file name too long", "use shorter names"),
        errno.ENOTDIR: ("a component of the path is a file, not a directory", "fix the path"),
        errno.EISDIR: ("is a directory, expected a file", "give a file path"),
        errno.EEXIST: ("exists and is not a directory", "give a directory path (new or existing) for the output"),
    }
    if exc.errno not in fixes:
        return None
    what, fix = fixes[exc.errno]
    return f"{where}: {what}; {fix}"


def _whole_number_at_least(text, minimum: int) -> int:
    try:
        value = int(text)
    except (TypeError, ValueError):
        raise argparse.ArgumentTypeError(f"expected a whole number >= {minimum}, got {text!r}") from None
    if value < minimum:
        raise argparse.ArgumentTypeError(f"must be >= {minimum}, got {value}")
    return value


def positive_int(text) -> int:
    """argparse type: an integer >= 1."""
    return _whole_number_at_least(text, 1)


def nonneg_int(text) -> int:
    """argparse type: an integer >= 0."""
    return _whole_number_at_least(text, 0)


def add_execution_options(parser: argparse.ArgumentParser) -> None:
    """``--scheduler`` / ``--workers`` for stages that run on Dask (see toolkit.parallel)."""
    group = parser.add_argument_group("execution")
    group.add_argument("--scheduler", default="auto",
                       help="'auto' (in-process for 1 worker, else an embedded LocalCluster), 'sync', 'local', "
                            "or the address of an existing Dask scheduler (tcp://host:8786)")
    group.add_argument("--workers", type=positive_int, default=1, help="worker processes for an embedded cluster (>= 1)")


# -- the same name for the same thing in every tool ------------------------------------------------
# Every command declares its common options through these, so `--in`, `--out`, `--dataset`,
# `--chunk-size` and `--seed` mean one thing everywhere (the README's option table lists them).

def add_dataset(parser: argparse.ArgumentParser, required: bool = True,
                help: str = "dataset directory or its dataset.toml") -> None:
    parser.add_argument("--dataset", type=Path, required=required, default=None, help=help)


def add_inputs(parser: argparse.ArgumentParser, required: bool = True,
               help: str = "LAS/LAZ strips or directories of strips") -> None:
    parser.add_argument("--in", dest="inputs", type=Path, nargs="+", required=required, default=None,
                        metavar="PATH", help=help)


def add_out(parser: argparse.ArgumentParser, required: bool = True, help: str = "output directory") -> None:
    parser.add_argument("--out", type=Path, required=required, default=None, help=help)


def add_chunk_size(parser: argparse.ArgumentParser, default: int = 1_000_000) -> None:
    parser.add_argument("--chunk-size", type=positive_int, default=default,
                        help="points per read / write block (memory grows with it)")


def add_seed(parser: argparse.ArgumentParser, default: int = 0,
             help: str = "random seed; the same seed gives the same outputs") -> None:
    parser.add_argument("--seed", type=nonneg_int, default=default, help=help)


def options_from_args(cls, args: argparse.Namespace, **overrides):
    """The stage's options object from parsed arguments: every dataclass field whose name is an
    argument ``dest`` is taken from ``args`` (the parser's defaults come from the same dataclass,
    see :func:`toolkit.options.default_of`), ``overrides`` win."""
    import dataclasses

    values = {f.name: getattr(args, f.name) for f in dataclasses.fields(cls)
              if f.init and hasattr(args, f.name)}
    values.update(overrides)
    return cls(**values)
