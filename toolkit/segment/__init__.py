"""Image segmentation: Cityscapes CNNs (ESPNetv2, ESPNet / ESPNet-C), TorchScript and ONNX models, and label
images made elsewhere, behind one interface (:mod:`toolkit.segment.models`); the stage over a dataset
or a folder, :func:`run` with :class:`SegmentOptions` (:mod:`toolkit.segment.stage`), over the
per-image jobs of :mod:`toolkit.segment.jobs`. torch is optional (extra ``segment``) and imported
only when a torch model is built.
"""

from .jobs import SegmentReport
from .models import (Frame, ModelConfig, ModelSpec, Segmentation, Segmenter, build_segmenter,
                     convert_label_image)
from .stage import SegmentOptions, model_spec, run

__all__ = ["Frame", "ModelConfig", "ModelSpec", "SegmentOptions", "SegmentReport", "Segmentation", "Segmenter",
           "build_segmenter", "convert_label_image", "model_spec", "run"]
