"""Label transfer from segmented images to LiDAR points, with occlusion (paper sections 3.1, 3.2.2).

* :mod:`.voxels` — sparse voxel occupancy with a pyramid (hash set of packed keys).
* :mod:`.occlusion` — the two ray tracers (our voxel-pyramid DDA, Open3D over exposed faces) and
  the z-buffer.
* :mod:`.views` — candidate points of a view: time window and frustum.
* :mod:`.core` — :func:`transfer_labels` on any geometry; per-view accumulation.
* :mod:`.strip` — the dataset driver: one strip of one campaign, streamed, written as LAS/LAZ.
* :mod:`.stage` — :func:`run`, the whole stage on a dataset (what lt-transfer and the pipeline
  call): ``toolkit.transfer.run(open_dataset(path), out)``; :func:`load_options` reads the
  options of a finished transfer back.
* :mod:`.bench` — the measurements of the issue (throughput ratios, tracer agreement, memory).
"""

from .core import OCCLUSION_MODES, TransferOptions, View, accumulate_view, result_fields, transfer_labels
from .stage import TransferReport, load_options, run
from .voxels import VoxelGrid

__all__ = ["OCCLUSION_MODES", "TransferOptions", "TransferReport", "View", "VoxelGrid", "accumulate_view",
           "load_options", "result_fields", "run", "transfer_labels"]
