"""Image segmentation: Cityscapes CNNs (ESPNetv2, ESPNet / ESPNet-C), TorchScript and ONNX models, and label
images made elsewhere, behind one interface (:mod:`toolkit.segment.models`); the run over a dataset
or a folder (:mod:`toolkit.segment.jobs`). torch is optional (extra ``segment``) and imported only
when a torch model is built.
"""

from .models import (Frame, ModelConfig, ModelSpec, Segmentation, Segmenter, build_segmenter,
                     convert_label_image)

__all__ = ["Frame", "ModelConfig", "ModelSpec", "Segmentation", "Segmenter", "build_segmenter",
           "convert_label_image"]
