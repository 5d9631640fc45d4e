"""Every ESPNetv2 forward variant in one run, one thread, CPU seconds, medians of 3 (after 1 warm-up);
the table of docs/results/espnetv2_speed.md. Run from the checkout: python docs/results/espnetv2_variants.py"""
import os
import sys
import tempfile
import time
import warnings
from pathlib import Path
import cv2, numpy as np, torch
warnings.simplefilter("ignore")
torch.set_num_threads(1); cv2.setNumThreads(1)
ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))
from toolkit.segment import espnetv2 as e
from toolkit.segment.models import ESPNetv2Segmenter, Frame, channel_train_ids
W = ROOT.parent / "shared" / "data" / "espnetv2_cityscapes" / "espnetv2_s_2.0_city_1024x512.pth"
ONNX = Path(tempfile.mkdtemp()) / "espnetv2.onnx"
def T(fn, n=3):
    fn(); r = []
    for _ in range(n):
        c = time.process_time(); fn(); r.append(time.process_time() - c)
    return sorted(r)[n // 2]
x = torch.randn(1, 3, 512, 1024, generator=torch.Generator().manual_seed(0)); xc = x.contiguous(memory_format=torch.channels_last)
plain, _ = e.load_espnetv2(W)
folded, _ = e.load_espnetv2(W, fuse=True)
foldcl, _ = e.load_espnetv2(W, fuse=True); foldcl = foldcl.to(memory_format=torch.channels_last)
opt, _ = e.load_espnetv2(W); e.optimize_for_cpu(opt)
e.export(W, ONNX, (1024, 512))
net = cv2.dnn.readNetFromONNX(str(ONNX))
xn = x.numpy()
def cvf():
    net.setInput(xn); return net.forward()
lut = channel_train_ids("train_ids", 20)
rows = {}
with torch.inference_mode():
    ref = plain(x); lab_ref = ref.argmax(1)
    def agree(out): return float((torch.as_tensor(out).argmax(1) == lab_ref).float().mean())
    rows["plain (as specified, NCHW)"] = (T(lambda: plain(x)), 1.0)
    rows["BatchNorm folded, NCHW"] = (T(lambda: folded(x)), agree(folded(x)))
    rows["BatchNorm folded, channels-last (previous default)"] = (T(lambda: foldcl(xc)), agree(foldcl(xc)))
    rows["OpenCV dnn on the ONNX export (1 thread)"] = (T(cvf), agree(cvf()))
    rows["optimize_for_cpu, full-size logits"] = (T(lambda: opt(xc)), agree(opt(xc)))
    half = opt(xc, full_size=False)
    def half_labels():
        h = opt(xc, full_size=False)[0].permute(1, 2, 0).contiguous().numpy().transpose(2, 0, 1)
        return e.labels_from_half(h, (1024, 512), (1024, 512), lut)
    lab = half_labels()
    rows["optimize_for_cpu, half-size logits + compiled label kernel (labels at 1024x512)"] = (T(half_labels), float((torch.from_numpy(lab.astype(np.int64)) == torch.where(lab_ref < 19, lab_ref, 255)).float().mean()))
for k, (s, a) in rows.items():
    print(f"| {k} | {s:.3f} | {1/s:.2f} | {a:.6f} |")
print("load", os.getloadavg())
