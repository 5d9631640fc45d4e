"""The public API of ``toolkit`` (its ``__all__``): every name resolves, lazily, to what its
module defines, and ``import toolkit`` itself imports no heavy dependency."""

from __future__ import annotations

import importlib
import subprocess
import sys
import types
from pathlib import Path

import pytest

import toolkit

ROOT = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "open3d", "dask", "distributed", "numba", "laspy", "lightgbm", "sklearn", "cv2", "matplotlib")


def test_import_toolkit_is_light():
    code = ("import sys, toolkit; heavy = %r; print(','.join(m for m in heavy if m in sys.modules)); "
            "print(len(toolkit.__all__))" % (HEAVY,))
    done = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True)
    loaded, count = done.stdout.splitlines()
    assert loaded == "", f"import toolkit loaded {loaded}"
    assert int(count) == len(toolkit.__all__) > 20


@pytest.mark.parametrize("name", toolkit.__all__)
def test_every_public_name_resolves(name):
    value = getattr(toolkit, name)
    assert value is not None
    target = toolkit._API.get(name)
    if target is None:                  # __version__
        return
    module, _, attribute = target.partition(":")
    mod = importlib.import_module(module)
    if attribute:
        assert value is getattr(mod, attribute)
    else:
        assert isinstance(value, types.ModuleType) and value is mod


def test_names_are_listed_and_unknown_names_fail():
    assert set(toolkit.__all__) <= set(dir(toolkit))
    assert len(set(toolkit.__all__)) == len(toolkit.__all__)
    with pytest.raises(AttributeError, match="no attribute 'no_such_name'"):
        toolkit.no_such_name


def test_stage_modules_have_run_and_options_with_defaults():
    """Each stage module's run and its options class: the options are frozen dataclasses whose
    every field has a default (Options() is all defaults)."""
    import dataclasses

    for module, options in (("evaluation", "EvaluateOptions"), ("export", "ExportOptions")):
        assert callable(getattr(toolkit, module).run)
        cls = getattr(toolkit, options)
        opts = cls()
        assert dataclasses.is_dataclass(opts)
        with pytest.raises(dataclasses.FrozenInstanceError):
            setattr(opts, dataclasses.fields(cls)[0].name, None)
