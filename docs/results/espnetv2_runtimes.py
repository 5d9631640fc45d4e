"""ESPNetv2 s = 2.0 at 1024x512 on one thread: the lt-segment default graph (optimize_for_cpu) against
int8 post-training quantization and other CPU runtimes, CPU seconds (time.process_time) and wall per
forward, and argmax agreement with the fp32 graph on the four reference photos (KITTI 000000 / 000002,
nuScenes CAM_FRONT / CAM_BACK). Calibration: KITTI 000001 + the other nuScenes cameras (never the
photos agreement is measured on). The table of docs/results/espnetv2_speed.md, "int8 and other runtimes".

    python docs/results/espnetv2_runtimes.py torch-int8-x86 torch-int8-onednn ort ov ort-int8 ov-int8

onnxruntime / openvino are not project dependencies: install them aside for this script, e.g.
``pip install --target /tmp/rt onnxruntime openvino`` (then delete numpy from /tmp/rt) and put
/tmp/rt on PYTHONPATH after the checkout."""
import glob
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path

import cv2
import numpy as np
import torch

warnings.simplefilter("ignore")
torch.set_num_threads(1)
cv2.setNumThreads(1)
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from toolkit.segment import espnetv2 as e  # noqa: E402

D = ROOT.parent / "shared" / "data"
W = D / "espnetv2_cityscapes" / "espnetv2_s_2.0_city_1024x512.pth"
TMP = Path(tempfile.mkdtemp())
CALIB = [str(D / "kitti_object/training/image_2/000001.png")] + sorted(
    p for p in glob.glob(str(D / "nuscenes_sample/*.jpg")) if "CAM_FRONT__" not in p and "CAM_BACK__" not in p)
TEST = [str(D / "kitti_object/training/image_2/000000.png"), str(D / "kitti_object/training/image_2/000002.png")] + sorted(
    p for p in glob.glob(str(D / "nuscenes_sample/*.jpg")) if "CAM_FRONT__" in p or "CAM_BACK__" in p)


def prep(path):
    """The README's preprocessing at 1024x512: RGB uint8 resized INTER_LINEAR, /255, ImageNet mean/std."""
    img = np.ascontiguousarray(cv2.imread(path)[:, :, ::-1])
    img = cv2.resize(img, e.TRAIN_SIZE, interpolation=cv2.INTER_LINEAR).astype(np.float32) / 255
    img = (img - np.array(e.MEAN_RGB, np.float32)) / np.array(e.STD_RGB, np.float32)
    return torch.from_numpy(img.transpose(2, 0, 1).copy())[None]


class Half(torch.nn.Module):
    """The network up to the half-size logits (what lt-segment's label path uses)."""

    def __init__(self, m):
        super().__init__()
        self.m = m

    def forward(self, x):
        return self.m(x, full_size=False)


def report(name, fn, refs):
    """fn: NCHW float32 numpy -> logits; ``refs``: the fp32 argmax maps at the same size."""
    agree = []
    for p, r in zip(TEST, refs):
        agree.append(float((np.asarray(fn(prep(p).numpy())).argmax(1) == r).mean()))
    x = prep(TEST[0]).numpy()
    fn(x)
    cpu, wall = [], []
    for _ in range(3):
        c, t = time.process_time(), time.perf_counter()
        fn(x)
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - t)
    print(f"| {name} | {np.median(cpu):.3f} | {np.median(wall):.2f} | {' / '.join(f'{a:.4f}' for a in agree)} | "
          f"load {os.getloadavg()[0]:.1f}", flush=True)


def main(which):
    opt, _ = e.load_espnetv2(W)
    e.optimize_for_cpu(opt)

    def torch_opt(x):
        with torch.inference_mode():
            return opt(torch.from_numpy(x).contiguous(memory_format=torch.channels_last), full_size=False).numpy()
    refs = [torch_opt(prep(p).numpy()).argmax(1) for p in TEST]
    with torch.inference_mode():    # the ONNX exports end with the full-size up-sampling: compare at full size
        refs_full = [opt(prep(p).contiguous(memory_format=torch.channels_last)).numpy().argmax(1) for p in TEST]
    report("torch fp32, optimize_for_cpu (lt-segment default)", torch_opt, refs)

    for engine in ("x86", "onednn"):
        if f"torch-int8-{engine}" not in which:
            continue
        from torch.ao.quantization import QConfig, get_default_qconfig_mapping
        from torch.ao.quantization.observer import MinMaxObserver, PerChannelMinMaxObserver
        from torch.ao.quantization.quantize_fx import convert_fx, prepare_fx
        torch.backends.quantized.engine = engine
        m, _ = e.load_espnetv2(W, fuse=True)
        e.set_static_shapes(m, e.TRAIN_SIZE)
        mapping = get_default_qconfig_mapping(engine)      # x86: histogram observers, per-channel weights
        if engine == "onednn":
            mapping = mapping.set_global(QConfig(activation=MinMaxObserver.with_args(dtype=torch.quint8),
                                                 weight=PerChannelMinMaxObserver.with_args(
                                                     dtype=torch.qint8, qscheme=torch.per_channel_symmetric)))
        prepared = prepare_fx(Half(m), mapping, (torch.zeros(1, 3, 512, 1024),))
        with torch.no_grad():
            for p in CALIB[: 2 if engine == "x86" else 3]:
                prepared(prep(p))
        q = convert_fx(prepared)

        def run_q(x, q=q):
            with torch.no_grad():
                return q(torch.from_numpy(x)).numpy()
        report(f"torch int8 FX, {engine} backend", run_q, refs)

    need_onnx = any(k in which for k in ("ort", "ov", "ort-int8", "ov-int8"))
    if need_onnx:
        onnx = TMP / "espnetv2.onnx"
        e.export(W, onnx, e.TRAIN_SIZE)     # BatchNorm folded, full-size logits
    if "ort-int8" in which or "ov-int8" in which:
        from onnxruntime.quantization import (CalibrationDataReader, CalibrationMethod, QuantFormat, QuantType,
                                              quantize_static)

        class Reader(CalibrationDataReader):
            def __init__(self):
                self.it = iter([{"image": prep(p).numpy()} for p in CALIB[:3]])

            def get_next(self):
                return next(self.it, None)
        int8 = TMP / "espnetv2_int8.onnx"
        quantize_static(str(onnx), str(int8), Reader(), quant_format=QuantFormat.QDQ, per_channel=True,
                        activation_type=QuantType.QUInt8, weight_type=QuantType.QInt8,
                        calibrate_method=CalibrationMethod.MinMax)
    for key, path in (("ort", "onnx"), ("ort-int8", "int8")):
        if key in which:
            import onnxruntime as ort
            so = ort.SessionOptions()
            so.intra_op_num_threads = so.inter_op_num_threads = 1
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            so.add_session_config_entry("session.intra_op.allow_spinning", "0")
            s = ort.InferenceSession(str(onnx if path == "onnx" else int8), so, providers=["CPUExecutionProvider"])
            report(f"onnxruntime {ort.__version__} {'fp32' if path == 'onnx' else 'int8 QDQ'}",
                   lambda x, s=s: s.run(None, {"image": x})[0], refs_full)
    for key, path in (("ov", "onnx"), ("ov-int8", "int8")):
        if key in which:
            import openvino as ov
            core = ov.Core()
            cm = core.compile_model(core.read_model(str(onnx if path == "onnx" else int8)), "CPU",
                                    {"INFERENCE_NUM_THREADS": 1, "NUM_STREAMS": 1, "PERFORMANCE_HINT": "LATENCY",
                                     "ENABLE_CPU_PINNING": False, "INFERENCE_PRECISION_HINT": "f32"})
            req = cm.create_infer_request()
            report(f"OpenVINO {ov.__version__} {'fp32' if path == 'onnx' else 'int8 (the QDQ model)'}",
                   lambda x, req=req: req.infer({0: x})[0], refs_full)
    report("torch fp32, optimize_for_cpu (again, same run)", torch_opt, refs)


if __name__ == "__main__":
    main(set(sys.argv[1:]))
