"""One exception root for the whole toolkit.

Every error a user can cause with bad input is a :class:`InputError`: it knows *where* the problem
is (a file, a manifest key), *what* is wrong and *how to fix it*, and renders as one line::

    error: campaigns[0].trajectory: file not found; check the path relative to the manifest

Command tools catch :class:`ToolkitError`, print that line and exit with status 2, so users never
see a traceback for a problem in their data.
"""

from __future__ import annotations

import re

# numpy 2 reprs scalars as np.float64(1.5): error lines show the plain number.
_NP_SCALAR = re.compile(r"np\.(?:float|int|uint|bool|str)_?\d*\((.*?)\)")


class ToolkitError(Exception):
    """Root of every exception the toolkit raises on purpose."""


class InputError(ToolkitError, ValueError):
    """Bad input: a file, an option or a value the toolkit cannot use.

    Parameters
    ----------
    where : str
        The file path, manifest key or option that holds the problem.
    what : str
        What is wrong, naming the value and the expectation.
    fix : str, optional
        What the user can do about it.
    """

    def __init__(self, where: str, what: str, fix: str = ""):
        self.where = _NP_SCALAR.sub(r"\1", str(where))
        self.what = _NP_SCALAR.sub(r"\1", str(what))
        # Every error line says what to do: without a specific fix, at least which input to change.
        self.fix = fix or f"correct {self.where} and run again"
        super().__init__(self.line())

    def line(self) -> str:
        text = f"{self.where}: {self.what}"
        return f"{text}; {self.fix}" if self.fix else text


class ManifestError(InputError):
    """A dataset manifest has one or more problems; ``problems`` lists (key, message) pairs."""

    def __init__(self, path: str, problems: list[tuple[str, str]]):
        self.problems = list(problems)
        first_key, first_msg = self.problems[0]
        more = f" (+{len(self.problems) - 1} more problem(s))" if len(self.problems) > 1 else ""
        fix = (f"fix {first_key} in the manifest" if len(self.problems) == 1 else
               f"fix these in the manifest; `lt-info {path}` lists all {len(self.problems)} (one per line without -q)")
        super().__init__(f"{path}: {first_key}", first_msg + more, fix)

    def report(self) -> str:
        return "\n".join(f"{key}: {msg}" for key, msg in self.problems)


class PointFileError(InputError):
    """A point file (LAS/LAZ/PLY/BIN) is malformed, truncated or unreadable."""


class TrajectoryError(InputError):
    """A trajectory cannot answer a query: a time outside its coverage or inside a gap."""


class OutputExistsError(InputError):
    """An output exists already and ``--overwrite`` was not given."""

    def __init__(self, path: str):
        super().__init__(path, "output exists already", "pass --overwrite to replace it, or choose another path")


class MissingDependencyError(ToolkitError, ImportError):
    """An optional dependency is needed for this feature; the message says how to install it."""

    def __init__(self, package: str, feature: str, extra: str | None = None):
        hint = f"pip install 'lidar-label-transfer[{extra}]'" if extra else f"pip install {package}"
        self.line_text = f"{package}: needed for {feature} but not importable; {hint}"
        super().__init__(self.line_text)

    def line(self) -> str:
        return self.line_text
