"""lidar-label-transfer: label transfer from segmented images to mobile-mapping point clouds.

The public API, for notebooks and scripts (every name is imported on first use, so
``import toolkit`` stays light: no torch, Open3D or Dask until a stage needs them)::

    import toolkit
    from toolkit import SimulateOptions, TransferOptions
    toolkit.simulate.run("sim", SimulateOptions(preset="tiny"))          # a dataset with exact truth
    ds = toolkit.open_dataset("sim/dataset")
    report = toolkit.transfer.run(ds, "labelled", TransferOptions())    # -> TransferReport
    toolkit.evaluation.run("labelled", "eval").original.mean_iou

Every stage is a module with one function ``run`` (``toolkit.cleaning`` has ``train`` / ``apply``
/ ``table`` / ``calibrate``) taking one frozen options object (``<Stage>Options``, the one place
its defaults live) and returning a report (``<Stage>Report``); the ``lt-*`` commands and
``lt-pipeline`` call the same functions. See the README's "Library use".

Data flows one way through the subpackages (``docs/architecture.md`` has the import rule)::

    io -> geometry -> transfer -> occupancy -> features -> cleaning -> evaluation

``viz`` and ``tools`` sit on top and import from here, never the reverse.
"""

import warnings as _warnings

from ._version import __version__

# numba tries its TBB threading layer first and warns in every worker process when the installed
# TBB is older than it needs; it then falls back to OpenMP / workqueue by itself, so the line tells
# a user nothing they can act on. Filtered here because every process of a run imports toolkit.
_warnings.filterwarnings("ignore", message="The TBB threading layer requires TBB version")

#: public name -> "module" (a stage module) or "module:attribute"
_API = {
    # data: datasets, points, files, labels
    "open_dataset": "toolkit.dataset:open_dataset",
    "Dataset": "toolkit.dataset:Dataset",
    "PointCloud": "toolkit.records:PointCloud",
    "read_points": "toolkit.io.las:read_points",
    "write_points": "toolkit.io.las:write_points",
    "LasSource": "toolkit.io.las:LasSource",
    "LasWriter": "toolkit.io.las:LasWriter",
    "CITYSCAPES": "toolkit.labels:CITYSCAPES",
    "PAPER_EVAL_CLASSES": "toolkit.labels:PAPER_EVAL_CLASSES",
    # execution and errors
    "Executor": "toolkit.parallel:Executor",
    "ToolkitError": "toolkit.errors:ToolkitError",
    "InputError": "toolkit.errors:InputError",
    "OutputExistsError": "toolkit.errors:OutputExistsError",
    "options_from_mapping": "toolkit.options:options_from_mapping",
    # the stages: each a module with run() (cleaning: train / apply / table / calibrate)
    "simulate": "toolkit.simulate",
    "importers": "toolkit.importers",
    "segment": "toolkit.segment",
    "transfer": "toolkit.transfer",
    "align": "toolkit.align",
    "occupancy": "toolkit.occupancy",
    "cluster": "toolkit.cluster",
    "cleaning": "toolkit.cleaning",
    "evaluation": "toolkit.evaluation",
    "export": "toolkit.export",
    # their options and reports
    "SimulateOptions": "toolkit.simulate:SimulateOptions",
    "SimulateReport": "toolkit.simulate:SimulateReport",
    "ImportOptions": "toolkit.importers:ImportOptions",
    "ImportReport": "toolkit.importers:ImportReport",
    "SegmentOptions": "toolkit.segment:SegmentOptions",
    "SegmentReport": "toolkit.segment:SegmentReport",
    "TransferOptions": "toolkit.transfer:TransferOptions",
    "TransferReport": "toolkit.transfer:TransferReport",
    "AlignOptions": "toolkit.align:AlignOptions",
    "AlignReport": "toolkit.align:AlignReport",
    "OccupancyOptions": "toolkit.occupancy:OccupancyOptions",
    "OccupancyReport": "toolkit.occupancy:OccupancyReport",
    "ClusterOptions": "toolkit.cluster:ClusterOptions",
    "ClusterReport": "toolkit.cluster:ClusterReport",
    "TrainOptions": "toolkit.cleaning:TrainOptions",
    "ApplyOptions": "toolkit.cleaning:ApplyOptions",
    "TableOptions": "toolkit.cleaning:TableOptions",
    "CalibrateOptions": "toolkit.cleaning:CalibrateOptions",
    "TrainReport": "toolkit.cleaning:TrainReport",
    "ApplyReport": "toolkit.cleaning:ApplyReport",
    "TableReport": "toolkit.cleaning:TableReport",
    "CalibrationReport": "toolkit.cleaning:CalibrationReport",
    "EvaluateOptions": "toolkit.evaluation:EvaluateOptions",
    "EvaluateReport": "toolkit.evaluation:EvaluateReport",
    "ExportOptions": "toolkit.export:ExportOptions",
    "ExportReport": "toolkit.export:ExportReport",
    # the importers of real data formats
    "import_kitti_object": "toolkit.importers:import_kitti_object",
    "import_kitti_odometry": "toolkit.importers:import_kitti_odometry",
    "import_nuscenes": "toolkit.importers:import_nuscenes",
}

__all__ = ["__version__", *_API]


def __getattr__(name: str):
    """PEP 562: import a public name's module on first use and cache the value here."""
    target = _API.get(name)
    if target is None:
        raise AttributeError(f"module 'toolkit' has no attribute {name!r}")
    from importlib import import_module

    module, _, attribute = target.partition(":")
    value = import_module(module)
    if attribute:
        try:
            value = getattr(value, attribute)
        except AttributeError:
            raise AttributeError(f"toolkit.{name}: {module} has no {attribute!r} (yet)") from None
    globals()[name] = value
    return value


def __dir__():
    return sorted(set(globals()) | set(__all__))
