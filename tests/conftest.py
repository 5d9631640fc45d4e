"""Shared fixtures. Tests that need ../shared/data skip with a reason when it is absent."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = ROOT.parent / "shared" / "data"


def shared_path(*parts: str) -> Path:
    """Path under ../shared/data, skipping the test when it is missing."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"{path} is absent (real data lives in ../shared/data beside the checkout)")
    return path


@pytest.fixture(scope="module")
def one_torch_thread():
    """One torch thread for a module's network tests: `make test` runs two workers on two cores,
    and torch's default of one thread per core would oversubscribe them (its spinning threads are
    slow on busy cores). Modules ask for it with ``pytest.mark.usefixtures("one_torch_thread")``."""
    import torch

    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


@pytest.fixture(scope="module")
def street(tmp_path_factory) -> Path:
    """The transfer tests' synthetic one-campaign dataset: 2 strips of ~58 k points / 2 s, 2 cameras,
    18 images, exact label images, gt_label (one per test module)."""
    from toolkit.transfer.synthetic import write_dataset

    root = tmp_path_factory.mktemp("street")
    return write_dataset(root, seed=3, length=16.0, strips=2, points_per_line=400, image_size=(128, 96), focal=85.0)


def strips_by_both_tracers(dataset: Path, strip: int, tmp_path: Path):
    """Transfer one strip of the first campaign with the pyramid and the Open3D tracer (every
    point traced): the two summaries and the two output histograms."""
    from toolkit.dataset import open_dataset
    from toolkit.io.las import read_points
    from toolkit.transfer.core import TransferOptions
    from toolkit.transfer.strip import StripTask, transfer_strip

    ds = open_dataset(dataset)
    runs = [transfer_strip(StripTask(str(ds.path), 0, strip, str(tmp_path / f"{t}.laz"),
                                     TransferOptions(tracer=t, trace_per_voxel=False)))      # the tracers themselves
            for t in ("pyramid", "open3d")]
    hists = [read_points(tmp_path / f"{t}.laz").histogram() for t in ("pyramid", "open3d")]
    return runs, hists
