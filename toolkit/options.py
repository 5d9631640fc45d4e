"""Stage options as frozen dataclasses, built the same way from a CLI, a pipeline TOML table or code.

Every stage of the toolkit is one library function with one options object
(``toolkit.transfer.run(dataset, out, TransferOptions(...))``). The defaults live in the dataclass
and nowhere else: the ``lt-*`` command reads them for its ``--help`` and the pipeline for its
configuration, so the three ways of running a stage cannot drift apart.

:func:`options_from_mapping` is the one place a plain mapping (a TOML table, a JSON report's
``options``) becomes an options object: unknown keys and values of the wrong type are one
:class:`~toolkit.errors.InputError` naming the key, never a ``TypeError`` deep inside a stage.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from typing import Any, Mapping, TypeVar

from .errors import InputError

T = TypeVar("T")


def default_of(cls, name: str):
    """The default of field ``name`` of the options dataclass ``cls`` (for a CLI's ``default=``)."""
    for f in dataclasses.fields(cls):
        if f.name == name:
            if f.default is not dataclasses.MISSING:
                return f.default
            if f.default_factory is not dataclasses.MISSING:  # type: ignore[misc]
                return f.default_factory()  # type: ignore[misc]
            raise KeyError(f"{cls.__name__}.{name} has no default")
    raise KeyError(f"{cls.__name__} has no field {name!r}")


def option_names(cls) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


def options_to_dict(options) -> dict:
    """A plain, JSON-ready dict of an options object (tuples become lists)."""
    def plain(v):
        if isinstance(v, tuple):
            return [plain(x) for x in v]
        if dataclasses.is_dataclass(v) and not isinstance(v, type):
            return options_to_dict(v)
        return v
    return {f.name: plain(getattr(options, f.name)) for f in dataclasses.fields(options)}


def _accepts(hint, value) -> bool:
    """Whether ``value`` (from TOML / JSON) fits the annotation ``hint``; loose where TOML is loose."""
    if hint is Any or hint is object:
        return True
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return any(_accepts(h, value) for h in typing.get_args(hint))
    if hint is type(None):
        return value is None
    if origin is typing.Literal:
        return value in typing.get_args(hint)
    if origin in (tuple, list):
        return isinstance(value, (list, tuple))
    if origin is dict:
        return isinstance(value, Mapping)
    if hint is bool:
        return isinstance(value, bool)
    if hint is float:
        return isinstance(value, (int, float)) and not isinstance(value, bool)
    if hint is int:
        return isinstance(value, int) and not isinstance(value, bool)
    if isinstance(hint, type):
        return isinstance(value, hint) or (hint is str and isinstance(value, str))
    return True   # an annotation we do not check (a string forward reference we cannot resolve)


def options_from_mapping(cls: type[T], mapping: Mapping[str, Any] | None, where: str = "options",
                         **overrides) -> T:
    """``cls(**mapping, **overrides)`` with every key and type checked first (one line per problem).

    Keys may use ``-`` or ``_`` (``voxel-size`` = ``voxel_size``). Lists become tuples where the
    field is a tuple, ints become floats where the field is a float.
    """
    hints = typing.get_type_hints(cls)
    known = {f.name: f for f in dataclasses.fields(cls) if f.init}
    values: dict[str, Any] = {}
    for key, value in dict(mapping or {}).items():
        name = str(key).replace("-", "_")
        if name not in known:
            raise InputError(f"{where}: {key}", f"unknown option of {cls.__name__}",
                             f"use one of {', '.join(sorted(known))}")
        hint = hints.get(name, Any)
        if not _accepts(hint, value):
            raise InputError(f"{where}: {key}", f"expected {_describe(hint)}, got {value!r}",
                             f"see the {cls.__name__} documentation (default: {_default_text(known[name])})")
        if isinstance(value, list) and typing.get_origin(hint) in (tuple, None) or (
                isinstance(value, list) and any(typing.get_origin(h) is tuple for h in typing.get_args(hint))):
            value = tuple(value)
        if hint is float and isinstance(value, int):
            value = float(value)
        values[name] = value
    values.update(overrides)
    try:
        return cls(**values)
    except InputError:
        raise
    except (TypeError, ValueError) as exc:
        raise InputError(where, f"invalid {cls.__name__} ({exc})", "check the option values") from None


def _describe(hint) -> str:
    origin = typing.get_origin(hint)
    if origin in (typing.Union, types.UnionType):
        return " or ".join(_describe(h) for h in typing.get_args(hint))
    if hint is type(None):
        return "nothing (None)"
    if origin is typing.Literal:
        return "one of " + ", ".join(repr(a) for a in typing.get_args(hint))
    if origin in (tuple, list):
        return "a list"
    return getattr(hint, "__name__", str(hint))


def _default_text(field) -> str:
    if field.default is not dataclasses.MISSING:
        return repr(field.default)
    return "required"
