"""The strips of a run that compares campaigns: from a dataset manifest and/or strip directories.

lt-align and lt-occupancy take a dataset (``--dataset``), stage-output directories laid out
``<dir>/<campaign>/<strip>.laz`` (``--in``), or both; :func:`collect_strips` turns either into
one list of :class:`~toolkit.io.strips.StripRef` in campaign order. It sits at the dataset layer
(it reads the manifest); the file-level parts (``StripRef``, the campaign of a strip directory,
the common-frame checks from the LAS headers) are in :mod:`toolkit.io.strips`.
"""

from __future__ import annotations

from pathlib import Path

from .dataset import MANIFEST_NAME, Dataset, open_dataset
from .errors import InputError
from .io.strips import StripRef, campaign_of, find_strips
from .progress import log

__all__ = ["collect_strips", "dataset_and_inputs"]


def is_dataset(item) -> bool:
    """Whether ``item`` names a dataset (an opened one, a manifest file or a directory holding one)
    rather than strips."""
    if isinstance(item, Dataset):
        return True
    if isinstance(item, (str, Path)):
        path = Path(item)
        return (path.is_file() and path.suffix == ".toml") or (path.is_dir() and (path / MANIFEST_NAME).is_file())
    return False


def dataset_and_inputs(inputs, dataset=None):
    """(dataset, strip inputs) of a stage's first argument, which may be either: a dataset (see
    :func:`is_dataset`), one strip file or directory, or a list of them. A list is always strips.
    Neither given is an :class:`InputError`."""
    if inputs is not None and not isinstance(inputs, (list, tuple)):
        if dataset is None and is_dataset(inputs):
            return inputs, None
        inputs = [inputs]
    inputs = list(inputs) if inputs else None
    if dataset is None and not inputs:
        raise InputError("--dataset/--in", "no input given", "pass --dataset DIR and/or --in DIR")
    return dataset, inputs


def collect_strips(dataset=None, inputs=None) -> tuple[list[StripRef], list[str], int | None]:
    """Strips of every campaign, the campaign names (in index order) and the manifest's EPSG.

    From a dataset manifest (a path, or an opened :class:`~toolkit.dataset.Dataset`: campaign
    names and strips from it), from stage-output directories
    (``<dir>/<campaign>/<strip>.laz``: the campaign is the first directory; a strip directly under
    ``<dir>`` takes its ``campaign_id`` field), or both (strips from the directories, campaign order
    and EPSG from the manifest).
    """
    epsg = None
    manifest_names: list[str] = []
    pairs: list[tuple[str, Path, Path]] = []
    if dataset is not None:
        ds = dataset if isinstance(dataset, Dataset) else open_dataset(dataset)
        epsg = ds.epsg
        frames = [c.name for c in ds.campaigns if c.is_frames]
        for name in frames:   # single frames in their own sensor coordinates: nothing to align or count
            log.warning("campaign %s: single frames (no trajectory), skipped", name)
        manifest_names = [c.name for c in ds.campaigns if not c.is_frames]
        if not inputs:
            for c in ds.campaigns:
                if c.is_frames:
                    continue
                for s in c.strips:
                    pairs.append((c.name, Path(c.name) / s.name, s))
    if inputs:
        for rel, path in find_strips(inputs):
            name = campaign_of(rel, path)
            if dataset is not None and name in frames:
                continue
            pairs.append((name, rel, path))
    if not pairs and dataset is not None and frames:
        raise InputError("--dataset", f"no campaign with a trajectory: {len(frames)} frames campaign(s) skipped",
                         "alignment and occupancy compare campaigns of one place; single frames have nothing to compare")
    if not pairs:
        raise InputError("--in/--dataset", "no input strips", "pass --dataset DIR and/or --in DIR")
    found = sorted({name for name, _, _ in pairs})
    if manifest_names:
        unknown = [n for n in found if n not in manifest_names]
        if unknown:
            raise InputError(unknown[0], f"campaign directory {unknown[0]!r} is not a campaign of the manifest",
                             f"name the directories after the manifest's campaigns {manifest_names}")
        names = [n for n in manifest_names if n in found]
    else:
        names = found
    if len(names) < 2:
        skipped = f"; {len(frames)} frames campaign(s) skipped" if dataset is not None and frames else ""
        raise InputError("--in/--dataset", f"only {len(names)} campaign(s) with a trajectory found ({names}){skipped}",
                         "give strips of at least two campaigns as <dir>/<campaign>/<strip>.laz")
    index = {n: i for i, n in enumerate(names)}
    pairs.sort(key=lambda p: (index[p[0]], str(p[1])))
    strips = [StripRef(i, name, index[name], str(path), str(rel)) for i, (name, rel, path) in enumerate(pairs)]
    return strips, names, epsg
