"""ESPNetv2 (Mehta et al., CVPR 2019) for Cityscapes in torch, written from the specification in
``../shared/data/espnetv2_cityscapes/README.md``; module names follow the checkpoints' state-dict
keys, so the authors' weights (widths s = 2.0 and 1.5) load with ``strict=True``.

The width is not a parameter of the file: :func:`inspect_state_dict` reads the channels of every
level from the checkpoint's shapes and :class:`ESPNetv2` is built from them.

This module imports torch; import it only where a torch model is wanted (``toolkit.segment.models``
does so lazily).

>>> import torch
>>> net = ESPNetv2(WIDTHS[2.0]).eval()
>>> tuple(net(torch.zeros(1, 3, 64, 128)).shape)     # 20 channels at the input resolution
(1, 20, 64, 128)
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..labels import NUM_BINS as NUM_CLASSES  # 19 Cityscapes trainIds + "background" (channel 19 -> 255)
from ._deps import require_torch
from ._layers import BR, CB, CBR, flush_subnormals, read_state_dict  # noqa: F401 - part of this module's API

torch = require_torch("the ESPNetv2 segmenter")
nn = torch.nn
F = torch.nn.functional

BN_EPS = 1e-5
MEAN_RGB = (0.485, 0.456, 0.406)   # ImageNet, on pixels / 255
STD_RGB = (0.229, 0.224, 0.225)
TRAIN_SIZE = (1024, 512)           # width, height
SIZE_MULTIPLE = 16                 # four stride-2 levels
BRANCHES = 4                       # EESP's K
PROJ = 10                          # the pyramid pooling's projection width p
DECODER_WIDTHS = (64, 48, 32, NUM_CLASSES)
PYRAMID_SCALES = (2.0, 1.5, 1.0, 0.5, 0.1)
# Channels of level1..level4 per width s.
WIDTHS = {2.0: (32, 128, 256, 512), 1.5: (32, 96, 192, 384)}
LEVEL3_BLOCKS, LEVEL4_BLOCKS = 3, 7
# The keys that tell an ESPNetv2 checkpoint from others.
SIGNATURE_KEYS = ("base_net.level1.conv.weight", "base_net.level4_0.eesp.proj_1x1.conv.weight",
                  "bu_dec_l4.merge_layer.3.bias")


# -- encoder building blocks (keys <name>.conv / .bn / .act) ---------------------------------------

class DilatedDW(nn.Module):
    """Depthwise 3x3 convolution (no bias, no BN) with dilation d, padding d."""

    def __init__(self, n: int, stride: int, dilation: int):
        super().__init__()
        self.conv = nn.Conv2d(n, n, 3, stride=stride, padding=dilation, dilation=dilation, groups=n, bias=False)

    def forward(self, x):
        return self.conv(x)


def eesp_dilations(r_lim: int, k: int = BRANCHES) -> list[int]:
    """Dilations of EESP's branches: kernel sizes 3, 5, 7, ... (above ``r_lim`` -> 3), sorted, d = (k-1)/2.

    >>> eesp_dilations(13), eesp_dilations(9), eesp_dilations(7)
    ([1, 2, 3, 4], [1, 2, 3, 4], [1, 1, 2, 3])
    """
    sizes = sorted(s if s <= r_lim else 3 for s in (3 + 2 * i for i in range(k)))
    return [(s - 1) // 2 for s in sizes]


class EESP(nn.Module):
    """Extremely efficient spatial pyramid: grouped 1x1 reduce, K dilated depthwise branches with
    hierarchical fusion, BR, grouped 1x1 expand; residual + PReLU unless strided."""

    def __init__(self, n_in: int, n_out: int, stride: int = 1, r_lim: int = 7, k: int = BRANCHES):
        super().__init__()
        n = n_out // k
        if n * k != n_out:
            raise ValueError(f"EESP: {n_out} output channels do not split into {k} branches")
        self.stride = stride
        self.proj_1x1 = CBR(n_in, n, 1, groups=k)
        self.spp_dw = nn.ModuleList(DilatedDW(n, stride, d) for d in eesp_dilations(r_lim, k))
        self.conv_1x1_exp = CB(n_out, n_out, 1, groups=k)
        self.br_after_cat = BR(n_out)
        self.module_act = nn.PReLU(n_out)

    def forward(self, x):
        reduced = self.proj_1x1(x)
        branches = [self.spp_dw[0](reduced)]
        for conv in self.spp_dw[1:]:
            branches.append(conv(reduced) + branches[-1])
        expanded = self.conv_1x1_exp(self.br_after_cat(torch.cat(branches, 1)))
        if self.stride == 2:
            return expanded
        residual = getattr(self, "_static", None)
        if residual if residual is not None else expanded.shape == x.shape:
            expanded = expanded + x
        return self.module_act(expanded)


class DownSampler(nn.Module):
    """[3x3 avg pool of x, strided EESP(x)] concatenated, plus the input reinforcement (the RGB
    image pooled down to this level, CBR 3x3 then CB 1x1), then PReLU."""

    def __init__(self, n_in: int, n_out: int, r_lim: int):
        super().__init__()
        self.eesp = EESP(n_in, n_out - n_in, stride=2, r_lim=r_lim)
        self.avg = nn.AvgPool2d(3, stride=2, padding=1)
        self.inp_reinf = nn.Sequential(CBR(3, 3, 3), CB(3, n_out, 1))
        self.act = nn.PReLU(n_out)

    def forward(self, x, image, pyramid: list | None = None):
        """``pyramid``: the image's successive 3x3/2 average pools made so far (extended here and
        reused by the next level: the same values as pooling ``image`` from the start each time)."""
        pooled = self.avg(x)
        out = torch.cat([pooled, self.eesp(x)], 1)
        levels = pyramid if pyramid is not None else []
        static = getattr(self, "_static", None)       # (number of pools), see set_static_shapes
        if static is not None:
            while len(levels) < static:
                levels.append(F.avg_pool2d(levels[-1] if levels else image, 3, stride=2, padding=1))
            return self.act(out + self.inp_reinf(levels[static - 1]))
        h = pooled.shape[2]
        k = 0
        while True:      # as specified: pool at least once, until the heights match
            if k == len(levels):
                levels.append(F.avg_pool2d(levels[-1] if levels else image, 3, stride=2, padding=1))
            reinforced = levels[k]
            k += 1
            if reinforced.shape[2] == h:
                break
        self._pools_seen = k
        if x.is_contiguous(memory_format=torch.channels_last) and not x.is_contiguous():
            reinforced = reinforced.contiguous(memory_format=torch.channels_last)
        return self.act(out + self.inp_reinf(reinforced))


class Encoder(nn.Module):
    """ESPNetv2's base network up to level 4 (/16)."""

    def __init__(self, channels):
        super().__init__()
        c1, c2, c3, c4 = channels
        self.level1 = CBR(3, c1, 3, stride=2)
        self.level2_0 = DownSampler(c1, c2, r_lim=13)
        self.level3_0 = DownSampler(c2, c3, r_lim=11)
        self.level3 = nn.ModuleList(EESP(c3, c3, r_lim=9) for _ in range(LEVEL3_BLOCKS))
        self.level4_0 = DownSampler(c3, c4, r_lim=9)
        self.level4 = nn.ModuleList(EESP(c4, c4, r_lim=7) for _ in range(LEVEL4_BLOCKS))


# -- decoder building blocks (keys <name>.cbr.N / .br.N: Sequential inside) -----------------------

class SeqCBR(nn.Module):
    """conv (no bias) -> BN -> PReLU as ``cbr.0/1/2``."""

    def __init__(self, n_in: int, n_out: int, k: int, groups: int = 1):
        super().__init__()
        self.cbr = nn.Sequential(nn.Conv2d(n_in, n_out, k, padding=(k - 1) // 2, bias=False, groups=groups),
                                 nn.BatchNorm2d(n_out, eps=BN_EPS), nn.PReLU(n_out))

    def forward(self, x):
        return self.cbr(x)


class SeqBR(nn.Module):
    """BN -> PReLU as ``br.0/1``."""

    def __init__(self, n: int):
        super().__init__()
        self.br = nn.Sequential(nn.BatchNorm2d(n, eps=BN_EPS), nn.PReLU(n))

    def forward(self, x):
        return self.br(x)


class Shuffle(nn.Module):
    """Channel shuffle with ``groups`` groups."""

    def __init__(self, groups: int):
        super().__init__()
        self.groups = groups

    def forward(self, x):
        return x.unflatten(1, (self.groups, -1)).transpose(1, 2).flatten(1, 2)


# Set while exporting to ONNX: adaptive average pooling to sizes that do not divide the input has
# no ONNX operator, so it is written as two products with constant averaging matrices instead.
_EXPORTING = {"onnx": False}


def _pool_matrix(n_in: int, n_out: int):
    """(n_out, n_in) matrix of adaptive average pooling along one axis (PyTorch's bins), made in
    numpy so that a trace records it as one constant, not as an operation per element."""
    import numpy as np

    m = np.zeros((n_out, n_in), dtype=np.float32)
    for i in range(n_out):
        a, b = (i * n_in) // n_out, -((-(i + 1) * n_in) // n_out)
        m[i, a:b] = 1.0 / (b - a)
    return torch.from_numpy(m)


def adaptive_avg_pool(x, size):
    """``F.adaptive_avg_pool2d(x, size)``; as matrix products while exporting to ONNX."""
    if not _EXPORTING["onnx"]:
        return F.adaptive_avg_pool2d(x, size)
    h, w = int(x.shape[2]), int(x.shape[3])
    rows, cols = _pool_matrix(h, size[0]).to(x), _pool_matrix(w, size[1]).to(x)
    return torch.matmul(torch.matmul(rows, x), cols.t())


class EfficientPyrPool(nn.Module):
    """Project to p channels, one depthwise 3x3 per pyramid scale (2.0, 1.5, 1.0, 0.5, 0.1),
    concatenate, BR, shuffle, grouped 3x3 CBR, 1x1 to ``n_out`` (+ BR, or a bias when ``last``)."""

    def __init__(self, n_in: int, n_out: int, last: bool = False):
        super().__init__()
        self.last = last
        self.projection_layer = SeqCBR(n_in, PROJ, 1)
        self.stages = nn.ModuleList(nn.Conv2d(PROJ, PROJ, 3, padding=1, groups=PROJ, bias=False)
                                    for _ in PYRAMID_SCALES)
        n_cat = PROJ * len(PYRAMID_SCALES)
        self.merge_layer = nn.Sequential(SeqBR(n_cat), Shuffle(len(PYRAMID_SCALES)),
                                         SeqCBR(n_cat, PROJ, 3, groups=PROJ),
                                         nn.Conv2d(PROJ, n_out, 1, bias=last))
        if not last:
            self.br = SeqBR(n_out)

    def forward(self, x):
        x = self.projection_layer(x)
        h, w = getattr(self, "_static", None) or (int(x.shape[2]), int(x.shape[3]))
        outs = []
        for scale, stage in zip(PYRAMID_SCALES, self.stages):
            hs, ws = max(int(math.ceil(h * scale)), 5), max(int(math.ceil(w * scale)), 5)
            if scale > 1.0:
                y = F.interpolate(x, size=(hs, ws), mode="bilinear", align_corners=True)
                y = adaptive_avg_pool(stage(y), (h, w))
            elif scale < 1.0:
                y = stage(adaptive_avg_pool(x, (hs, ws)))
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=True)
            else:
                y = stage(x)
            outs.append(y)
        out = self.merge_layer(torch.cat(outs, 1))
        return out if self.last else self.br(out)


class EfficientPWConv(nn.Module):
    """Grouped 3x3 CBR (groups = gcd) gated by sigmoid(1x1 conv of the globally pooled input)."""

    def __init__(self, n_in: int, n_out: int):
        super().__init__()
        self.wt_layer = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Conv2d(n_in, n_out, 1, bias=False), nn.Sigmoid())
        self.expansion_layer = SeqCBR(n_in, n_out, 3, groups=math.gcd(n_in, n_out))

    def forward(self, x):
        return self.expansion_layer(x) * self.wt_layer(x)


def _up2(x):
    return F.interpolate(x, scale_factor=2.0, mode="bilinear", align_corners=True)


class ESPNetv2(nn.Module):
    """ESPNetv2 segmentation network: encoder to /16, bottom-up pyramid-pooling decoder; 20 logits
    at the input resolution. ``channels``: level1..level4 widths (:data:`WIDTHS`)."""

    def __init__(self, channels=WIDTHS[2.0]):
        super().__init__()
        c1, c2, c3, c4 = channels
        d1, d2, d3, d4 = DECODER_WIDTHS
        self.channels = tuple(int(c) for c in channels)
        self.base_net = Encoder(channels)
        self.bu_dec_l1 = EfficientPyrPool(c4, d1)
        self.merge_enc_dec_l2 = EfficientPWConv(c3, d1)
        self.bu_br_l2 = nn.Sequential(nn.BatchNorm2d(d1, eps=BN_EPS), nn.PReLU(d1))
        self.bu_dec_l2 = EfficientPyrPool(d1, d2)
        self.merge_enc_dec_l3 = EfficientPWConv(c2, d2)
        self.bu_br_l3 = nn.Sequential(nn.BatchNorm2d(d2, eps=BN_EPS), nn.PReLU(d2))
        self.bu_dec_l3 = EfficientPyrPool(d2, d3)
        self.merge_enc_dec_l4 = EfficientPWConv(c1, d3)
        self.bu_br_l4 = nn.Sequential(nn.BatchNorm2d(d3, eps=BN_EPS), nn.PReLU(d3))
        self.bu_dec_l4 = EfficientPyrPool(d3, d4, last=True)

    def forward(self, x, full_size: bool = True):
        """20 logits at the input's resolution; ``full_size=False``: at half of it, before the final
        bilinear up-sampling (:func:`labels_from_half` finishes a label map from those)."""
        static = getattr(self, "_static", None)
        if static is not None and not isinstance(x, torch.fx.Proxy) and tuple(x.shape[2:]) != static:
            raise ValueError(f"this ESPNetv2 is fixed to {static[1]}x{static[0]} (set_static_shapes); "
                             f"got {x.shape[3]}x{x.shape[2]}")
        enc = self.base_net
        l1 = enc.level1(x)                       # /2
        pyramid: list = []                       # the image pooled 1, 2, 3, 4 times, shared by the levels
        # The optimized graph pools the 3-channel image planar (NCHW): channels-last pooling of 3
        # channels measured several times slower; each pooled level is made channels-last for its conv.
        image = x.contiguous() if getattr(self, "optimized", False) else x
        l2 = enc.level2_0(l1, image, pyramid)    # /4
        l3 = enc.level3_0(l2, image, pyramid)    # /8
        for block in enc.level3:
            l3 = block(l3)
        l4 = enc.level4_0(l3, image, pyramid)    # /16
        for block in enc.level4:
            l4 = block(l4)
        d = self.bu_dec_l1(l4)
        d = self.bu_dec_l2(self.bu_br_l2(_up2(d) + self.merge_enc_dec_l2(l3)))
        d = self.bu_dec_l3(self.bu_br_l3(_up2(d) + self.merge_enc_dec_l3(l2)))
        d = self.bu_dec_l4(self.bu_br_l4(_up2(d) + self.merge_enc_dec_l4(l1)))   # /2
        if not full_size:
            return d
        return F.interpolate(d, size=static or (int(x.shape[2]), int(x.shape[3])), mode="bilinear", align_corners=True)


def _labels_kernel():
    """The compiled kernel of :func:`labels_from_half` (numba, imported on first use)."""
    global _LABELS_KERNEL
    if _LABELS_KERNEL is None:
        import numba as nb
        import numpy as np

        @nb.njit(cache=True)
        def kernel(logits, rows, cols, out_h, out_w, lut):
            h, w, c = logits.shape
            one = np.float32(1.0)
            sy = np.float32((h - 1) / (out_h - 1)) if out_h > 1 else np.float32(0.0)
            sx = np.float32((w - 1) / (out_w - 1)) if out_w > 1 else np.float32(0.0)
            x0s = np.empty(cols.size, np.int64)
            x1s = np.empty(cols.size, np.int64)
            axs = np.empty(cols.size, np.float32)
            for j in range(cols.size):
                fx = sx * np.float32(cols[j])
                x0 = min(int(fx), w - 1)
                x0s[j], x1s[j], axs[j] = x0, min(x0 + 1, w - 1), fx - np.float32(x0)
            out = np.empty((rows.size, cols.size), np.uint8)
            for i in range(rows.size):
                fy = sy * np.float32(rows[i])
                y0 = min(int(fy), h - 1)
                y1 = min(y0 + 1, h - 1)
                ay = fy - np.float32(y0)
                by = one - ay
                for j in range(cols.size):
                    x0, x1, ax = x0s[j], x1s[j], axs[j]
                    bx = one - ax
                    best = -np.inf
                    arg = 0
                    for k in range(c):
                        v = (by * (bx * logits[y0, x0, k] + ax * logits[y0, x1, k])
                             + ay * (bx * logits[y1, x0, k] + ax * logits[y1, x1, k]))
                        if v > best:
                            best, arg = v, k
                    out[i, j] = lut[arg]
            return out
        _LABELS_KERNEL = kernel
    return _LABELS_KERNEL


_LABELS_KERNEL = None


def labels_from_half(half, net_size: tuple[int, int], out_size: tuple[int, int], lut):
    """The label map at ``out_size`` (width, height) that lt-segment's post-processing makes, from
    one image's half-resolution logits ``half`` (C, h, w) (``ESPNetv2.forward(x, full_size=False)``):
    bilinear up-sampling (align_corners) to ``net_size``, argmax, ``lut`` (channel -> trainId), then
    ``cv2.INTER_NEAREST`` to ``out_size`` -- computed only at the network pixels that the nearest
    resize picks, without the full-size logits (20 floats per pixel written and read again)."""
    import cv2
    import numpy as np

    (net_w, net_h), (out_w, out_h) = net_size, out_size
    # cv2's own nearest mapping, read off index images (one per axis).
    cols = cv2.resize(np.arange(net_w, dtype=np.float32)[None, :], (out_w, 1), interpolation=cv2.INTER_NEAREST)[0]
    rows = cv2.resize(np.arange(net_h, dtype=np.float32)[:, None], (1, out_h), interpolation=cv2.INTER_NEAREST)[:, 0]
    hwc = np.ascontiguousarray(np.asarray(half, dtype=np.float32).transpose(1, 2, 0))
    return _labels_kernel()(hwc, rows.astype(np.int64), cols.astype(np.int64), int(net_h), int(net_w),
                            np.asarray(lut, dtype=np.uint8))


# -- checkpoints -----------------------------------------------------------------------------------

@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint holds: the width s (None when the channels match no published width),
    the channels of level1..level4, parameters, and how many subnormal weights were zeroed."""

    path: str
    width: float | None
    channels: tuple[int, int, int, int]
    parameters: int
    subnormals: int = 0


def is_espnetv2_state(state) -> bool:
    """Whether a state dict has ESPNetv2's keys (its signature keys are all there)."""
    return isinstance(state, dict) and all(k in state for k in SIGNATURE_KEYS)


def inspect_state_dict(state: dict, where: str = "weights") -> tuple[float | None, tuple[int, int, int, int]]:
    """(width s, channels of level1..4) from a state dict's shapes; :class:`InputError` if no ESPNetv2."""
    if not is_espnetv2_state(state):
        raise InputError(where, "not an ESPNetv2 state dict (no base_net.level1 / level4_0 / bu_dec_l4 keys)",
                         "pass espnetv2_s_2.0_city_1024x512.pth or espnetv2_s_1.5_city_1024x512.pth, or another --model")
    try:
        channels = (int(state["base_net.level1.conv.weight"].shape[0]),
                    int(state["base_net.level2_0.act.weight"].shape[0]),
                    int(state["base_net.level3_0.act.weight"].shape[0]),
                    int(state["base_net.level4_0.act.weight"].shape[0]))
    except (KeyError, AttributeError, IndexError):
        raise InputError(where, "ESPNetv2 keys without the DownSampler activations", "pass an unmodified checkpoint") from None
    width = next((s for s, c in WIDTHS.items() if c == channels), None)
    return width, channels


def fuse_batchnorm(model: "ESPNetv2") -> "ESPNetv2":
    """Fold every eval-mode BatchNorm that directly follows a convolution into it (the same outputs
    up to float rounding, fewer passes over the feature maps). Returns the model, changed in place;
    its state dict no longer has the checkpoint's keys."""
    from torch.nn.utils.fusion import fuse_conv_bn_eval

    for mod in list(model.modules()):
        if isinstance(mod, (CBR, CB)):
            mod.conv = fuse_conv_bn_eval(mod.conv, mod.bn)
            mod.bn = nn.Identity()
        elif isinstance(mod, SeqCBR):
            mod.cbr = nn.Sequential(fuse_conv_bn_eval(mod.cbr[0], mod.cbr[1]), mod.cbr[2])
    return model


# -- the CPU inference graph -----------------------------------------------------------------------
#
# The same arithmetic as ESPNetv2 (BatchNorm folded), rearranged for one CPU core; see
# docs/results/espnetv2_speed.md for what each change measured. Built from a loaded model by
# :func:`optimize_for_cpu`; the plain graph stays what ``load_espnetv2`` returns.

class FastConv(nn.Module):
    """A convolution run through oneDNN directly on CPU float32 input. torch sends single-threaded
    1x1 convolutions to its im2col path instead (and channels-last input through two layout copies),
    which measured 1.5-2x slower than oneDNN on ESPNetv2's grouped 1x1 convolutions."""

    def __init__(self, conv: nn.Conv2d):
        super().__init__()
        self.weight = nn.Parameter(conv.weight.detach().clone(), requires_grad=False)
        self.bias = None if conv.bias is None else nn.Parameter(conv.bias.detach().clone(), requires_grad=False)
        self.stride, self.padding = tuple(conv.stride), tuple(conv.padding)
        self.dilation, self.groups = tuple(conv.dilation), int(conv.groups)

        k = tuple(conv.kernel_size)
        # A 1x1 convolution of a channels-last map is one matrix product (N*H*W, C_in) x (C_in, C_out):
        # for the few-channel inputs (the RGB reinforcement, the decoder's 10 channels) oneDNN measured
        # several times slower than MKL's product.
        self.matmul = k == (1, 1) and self.groups == 1 and self.stride == (1, 1) and self.padding == (0, 0)

    def forward(self, x):
        if x.device.type == "cpu" and x.dtype == torch.float32 and not torch.jit.is_tracing():
            if self.matmul and x.is_contiguous(memory_format=torch.channels_last):
                n, c, h, w = x.shape
                flat = x.permute(0, 2, 3, 1).reshape(n * h * w, c)
                wt = self.weight.view(self.weight.shape[0], c).t()
                out = torch.addmm(self.bias, flat, wt) if self.bias is not None else torch.mm(flat, wt)
                return out.view(n, h, w, -1).permute(0, 3, 1, 2)
            return torch.ops.aten.mkldnn_convolution(x, self.weight, self.bias, list(self.padding), list(self.stride),
                                                     list(self.dilation), self.groups)
        return F.conv2d(x, self.weight, self.bias, self.stride, self.padding, self.dilation, self.groups)


def _scaled_conv(conv, scale, shift) -> nn.Conv2d:
    """``conv`` followed by the per-channel affine ``y * scale + shift``, as one convolution."""
    out = nn.Conv2d(conv.in_channels, conv.out_channels, conv.kernel_size, conv.stride, conv.padding,
                    conv.dilation, conv.groups, bias=True)
    with torch.no_grad():
        out.weight.copy_(conv.weight * scale.view(-1, 1, 1, 1))
        bias = conv.bias if conv.bias is not None else torch.zeros_like(shift)
        out.bias.copy_(bias * scale + shift)
    return out


def _pooled_by_two(conv: nn.Conv2d) -> nn.Conv2d:
    """A stride-1 3x3 depthwise convolution (padding 1) followed by 2x2 average pooling, as one
    4x4 depthwise convolution of stride 2 (padding 1): the same sums, a quarter of the outputs and
    no full-size intermediate (the s = 2.0 pyramid stage works at twice the input size)."""
    out = nn.Conv2d(conv.in_channels, conv.out_channels, 4, stride=2, padding=1, groups=conv.groups,
                    bias=conv.bias is not None)
    with torch.no_grad():
        k = conv.weight
        w = torch.zeros(k.shape[0], k.shape[1], 4, 4, dtype=k.dtype)
        for dy in (0, 1):
            for dx in (0, 1):
                w[:, :, dy:dy + 3, dx:dx + 3] += k / 4.0
        out.weight.copy_(w)
        if conv.bias is not None:
            out.bias.copy_(conv.bias)
    return out


def _avg_pool(x, size):
    """Adaptive average pooling; plain ``avg_pool2d`` (the same windows, faster) when the size divides."""
    h, w = int(x.shape[2]), int(x.shape[3])
    if h % size[0] == 0 and w % size[1] == 0:
        kh, kw = h // size[0], w // size[1]
        return x if (kh, kw) == (1, 1) else F.avg_pool2d(x, (kh, kw))
    return F.adaptive_avg_pool2d(x, size)


def _bn_affine(bn: nn.BatchNorm2d):
    scale = bn.weight / torch.sqrt(bn.running_var + bn.eps)
    return scale.detach(), (bn.bias - bn.running_mean * scale).detach()


class FastPyrPool(nn.Module):
    """:class:`EfficientPyrPool` without its concatenation and channel shuffle.

    The shuffle makes group a of the grouped 3x3 merge convolution read channel a of every pyramid
    stage, so that convolution is a sum over the stages of one depthwise 3x3 convolution each (its
    weights ``[:, b]``). The BatchNorm of the concatenation is folded into each stage's depthwise
    convolution (bilinear resampling and average pooling have weights summing to 1, so a per-channel
    affine commutes with them); its PReLU is applied per stage; the final 1x1 convolution takes the
    BatchNorm that follows it. In channels-last memory the shuffle alone was a 5-way strided copy of
    the 50 channels at half the input resolution: the most expensive single operation of the network."""

    def __init__(self, pool: EfficientPyrPool):
        super().__init__()
        n = len(PYRAMID_SCALES)
        self.last = pool.last
        self.projection_layer = pool.projection_layer        # SeqCBR, BatchNorm already folded
        bn50, prelu50 = pool.merge_layer[0].br[0], pool.merge_layer[0].br[1]
        scale, shift = _bn_affine(bn50)
        merge = pool.merge_layer[2].cbr            # (conv 50 -> 10, groups 10) [+ BN folded] -> PReLU
        conv3, act3 = merge[0], merge[-1]
        if isinstance(merge[1], nn.BatchNorm2d):
            s3, t3 = _bn_affine(merge[1])
            conv3 = _scaled_conv(conv3, s3, t3)
        stages, acts, merges = [], [], []
        for b, stage in enumerate(pool.stages):
            sl = slice(b * PROJ, (b + 1) * PROJ)
            conv = _scaled_conv(stage, scale[sl], shift[sl])
            if PYRAMID_SCALES[b] == 2.0:
                conv = _pooled_by_two(conv)
            stages.append(FastConv(conv))
            act = nn.PReLU(PROJ)
            with torch.no_grad():
                act.weight.copy_(prelu50.weight[sl])
            acts.append(act)
            dw = nn.Conv2d(PROJ, PROJ, 3, padding=1, groups=PROJ, bias=b == 0)
            with torch.no_grad():
                dw.weight.copy_(conv3.weight[:, b:b + 1])
                if b == 0 and conv3.bias is not None:
                    dw.bias.copy_(conv3.bias)
                elif b == 0:
                    dw.bias.zero_()
            merges.append(FastConv(dw))
        self.stages, self.acts, self.merges = nn.ModuleList(stages), nn.ModuleList(acts), nn.ModuleList(merges)
        self.merge_act = act3
        last = pool.merge_layer[3]
        if not pool.last:
            s4, t4 = _bn_affine(pool.br.br[0])
            last = _scaled_conv(last, s4, t4)
            self.out_act = pool.br.br[1]
        self.out_conv = FastConv(last)

    def forward(self, x):
        x = self.projection_layer(x)
        h, w = int(x.shape[2]), int(x.shape[3])
        total = None
        for scale, stage, act, merge in zip(PYRAMID_SCALES, self.stages, self.acts, self.merges):
            hs, ws = max(int(math.ceil(h * scale)), 5), max(int(math.ceil(w * scale)), 5)
            if scale > 1.0:
                y = F.interpolate(x, size=(hs, ws), mode="bilinear", align_corners=True)
                y = stage(y) if scale == 2.0 else _avg_pool(stage(y), (h, w))   # 2.0: pooled in the conv
            elif scale < 1.0:
                y = stage(_avg_pool(x, (hs, ws)))
                y = F.interpolate(y, size=(h, w), mode="bilinear", align_corners=True)
            else:
                y = stage(x)
            y = merge(act(y))
            total = y if total is None else total.add_(y)
        out = self.out_conv(self.merge_act(total))
        return out if self.last else self.out_act(out)


def optimize_for_cpu(model: "ESPNetv2") -> "ESPNetv2":
    """The inference graph of an eval-mode ESPNetv2, changed in place: BatchNorm folded
    (:func:`fuse_batchnorm`), the pyramid poolings as :class:`FastPyrPool`, every convolution as
    :class:`FastConv`, channels-last memory. The same function as the plain graph up to float
    rounding (tests/test_segment_speed.py); its state dict no longer has the checkpoint's keys."""
    fuse_batchnorm(model)
    for name in ("bu_dec_l1", "bu_dec_l2", "bu_dec_l3", "bu_dec_l4"):
        setattr(model, name, FastPyrPool(getattr(model, name)))

    def swap(parent):
        for key, child in parent.named_children():
            if isinstance(child, nn.Conv2d):
                setattr(parent, key, FastConv(child))
            else:
                swap(child)
    swap(model)
    model.optimized = True
    return model.to(memory_format=torch.channels_last).eval()


def sidecar(input_size: tuple[int, int]) -> dict:
    """The JSON sidecar (:class:`~toolkit.segment.models.ModelConfig`) of an exported ESPNetv2."""
    return {"channel_order": "rgb", "scale": 1.0 / 255.0, "mean": list(MEAN_RGB), "std": list(STD_RGB),
            "input_size": [int(input_size[0]), int(input_size[1])], "size_multiple": SIZE_MULTIPLE,
            "output": "logits", "classes": "train_ids", "resize_first": True, "size_rounding": "nearest"}


def export(weights, path, input_size: tuple[int, int] = TRAIN_SIZE, opset: int = 17) -> Path:
    """Export the checkpoint at ``weights`` for one network size (width, height): TorchScript
    (``.pt``, traced) or ONNX (any other suffix ``.onnx``), plus its JSON sidecar beside it, so
    ``lt-segment --weights PATH`` runs it with ESPNetv2's conventions. The pyramid pooling's sizes
    depend on the input size, so the exported graph is fixed to it."""
    import json
    import warnings

    from ..io.atomic import write_text_atomic

    path = Path(path)
    w, h = int(input_size[0]), int(input_size[1])
    if w % SIZE_MULTIPLE or h % SIZE_MULTIPLE:
        raise InputError("input size", f"{w}x{h} is no multiple of {SIZE_MULTIPLE}", "e.g. 1024x512")
    model, _ = load_espnetv2(weights, fuse=True)
    example = torch.zeros(1, 3, h, w)
    with warnings.catch_warnings(), torch.no_grad():
        warnings.simplefilter("ignore")      # tracer warnings about the fixed sizes; TorchScript's deprecation
        if path.suffix.lower() == ".onnx":
            _EXPORTING["onnx"] = True
            try:
                torch.onnx.export(model, (example,), str(path), dynamo=False, opset_version=opset,
                                  input_names=["image"], output_names=["logits"], dynamic_axes={"image": {0: "n"},
                                                                                                "logits": {0: "n"}})
            finally:
                _EXPORTING["onnx"] = False
        else:
            torch.jit.save(torch.jit.trace(model, example), str(path))
    write_text_atomic(path.with_suffix(".json"), json.dumps(sidecar((w, h)), indent=1) + "\n", overwrite=True)
    return path


def load_espnetv2(path, device: str = "cpu", fuse: bool = False):
    """Build the ESPNetv2 whose widths the checkpoint at ``path`` has and load it strictly.

    Subnormal weights are zeroed; ``fuse`` folds BatchNorms into their convolutions after loading.
    Returns ``(model in eval mode on device, CheckpointInfo)``.
    """
    state = read_state_dict(path)
    width, channels = inspect_state_dict(state, str(path))
    tensors = {k: v for k, v in state.items() if isinstance(v, torch.Tensor)}
    subnormals = sum(int(((v.abs() < torch.finfo(v.dtype).tiny) & (v != 0)).sum())
                     for v in tensors.values() if v.is_floating_point())
    state = {k: flush_subnormals(v) if isinstance(v, torch.Tensor) else v for k, v in state.items()}
    model = ESPNetv2(channels)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(path, f"does not match ESPNetv2 with channels {channels}: {str(exc).splitlines()[0][:200]}",
                         "pass an unmodified ESPNetv2 Cityscapes checkpoint") from None
    n_params = sum(int(t.numel()) for t in model.parameters())
    model.eval()
    if fuse:
        fuse_batchnorm(model)
    model.to(device)
    return model, CheckpointInfo(str(path), width, channels, n_params, subnormals)


def set_static_shapes(model: "ESPNetv2", size: tuple[int, int]) -> "ESPNetv2":
    """Fix the shape-dependent choices of the plain graph for one network size (width, height), so
    that ``torch.fx`` can trace it (int8 quantization): the residual of each EESP, the number of
    image poolings of each DownSampler, the size of each pyramid pooling and of the output. Found by
    running the model once at that size; the model computes the same afterwards, at that size only."""
    w, h = int(size[0]), int(size[1])
    found = {}

    def pre(mod, args):
        found[mod] = tuple(int(v) for v in args[0].shape)

    hooks = [m.register_forward_pre_hook(pre) for m in model.modules() if isinstance(m, (EESP, EfficientPyrPool))]
    try:
        with torch.no_grad():
            model(torch.zeros(1, 3, h, w), full_size=True)
    finally:
        for hk in hooks:
            hk.remove()
    for mod in model.modules():
        if isinstance(mod, EESP) and mod.stride == 1:
            mod._static = found[mod][1] == mod.conv_1x1_exp.conv.out_channels
        elif isinstance(mod, DownSampler):
            mod._static = mod._pools_seen
        elif isinstance(mod, EfficientPyrPool):
            _, _, ph, pw = found[mod]
            mod._static = (ph, pw)
    model._static = (h, w)
    return model
