"""ESPNet and ESPNet-C (Mehta et al., ECCV 2018) in torch, written from the specification in
``../shared/data/espnet_cityscapes/README.md``; module names follow the checkpoints' state-dict keys,
so the authors' Cityscapes weights load with ``strict=True``.

This module imports torch; import it only where a torch model is wanted (``toolkit.segment.models``
does so lazily and turns a missing torch into :class:`~toolkit.errors.MissingDependencyError`).

>>> import torch
>>> net = ESPNetC(p=2, q=3).eval()
>>> tuple(net(torch.zeros(1, 3, 64, 128)).shape)     # 20 classes at 1/8 resolution
(1, 20, 8, 16)
>>> tuple(ESPNet(p=2, q=3).eval()(torch.zeros(1, 3, 64, 128)).shape)
(1, 20, 64, 128)
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

from ..errors import InputError
from ..labels import NUM_BINS as NUM_CLASSES  # 19 Cityscapes trainIds + the extra "ignore" channel (19)
from ._deps import require_torch
from ._layers import BR as _BR, CBR as _CBR, flush_subnormals, read_state_dict  # noqa: F401 - part of the API

torch = require_torch("the ESPNet segmenter")
nn = torch.nn

BN_EPS = 1e-3
# Pre-processing the weights were trained with (BGR order, 0..255): ((pixel - mean) / std) / 255.
MEAN_BGR = (72.3923111, 82.90893555, 73.15840149)
STD_BGR = (45.3192215, 46.15289307, 44.91483307)
TRAIN_SIZE = (1024, 512)  # width, height
# Output stride: the network's inputs must have sides divisible by this (the decoder's transposed
# convolutions double sizes exactly, so the skip concatenations need even sizes at every level).
SIZE_MULTIPLE = 8


def CBR(n_in: int, n_out: int, k: int, stride: int = 1):
    """conv k x k (padding (k-1)/2, no bias) -> BatchNorm (ESPNet's eps) -> PReLU(per channel)."""
    return _CBR(n_in, n_out, k, stride, eps=BN_EPS)


def BR(n: int):
    """BatchNorm (ESPNet's eps) -> PReLU(per channel)."""
    return _BR(n, eps=BN_EPS)


class Conv(nn.Module):
    """A bare convolution (no bias), dilated when asked; wrapped so the key reads ``<name>.conv.weight``."""

    def __init__(self, n_in: int, n_out: int, k: int, stride: int = 1, dilation: int = 1):
        super().__init__()
        self.conv = nn.Conv2d(n_in, n_out, k, stride=stride, padding=(k - 1) // 2 * dilation,
                              dilation=dilation, bias=False)

    def forward(self, x):
        return self.conv(x)


class _SpatialPyramid(nn.Module):
    """The shared part of both ESP blocks: reduce with ``c1``, five parallel dilated 3x3 branches,
    hierarchical feature fusion (running sums of the dilated branches, which removes gridding), concat."""

    def __init__(self, n_in: int, n_out: int, reduce_k: int, reduce_stride: int):
        super().__init__()
        n = n_out // 5
        n1 = n_out - 4 * n
        self.c1 = Conv(n_in, n, reduce_k, stride=reduce_stride)
        self.d1 = Conv(n, n1, 3, dilation=1)
        self.d2 = Conv(n, n, 3, dilation=2)
        self.d4 = Conv(n, n, 3, dilation=4)
        self.d8 = Conv(n, n, 3, dilation=8)
        self.d16 = Conv(n, n, 3, dilation=16)

    def pyramid(self, x):
        reduced = self.c1(x)
        s2 = self.d2(reduced)
        s4 = s2 + self.d4(reduced)
        s8 = s4 + self.d8(reduced)
        s16 = s8 + self.d16(reduced)
        return torch.cat([self.d1(reduced), s2, s4, s8, s16], 1)


class ESPBlock(_SpatialPyramid):
    """ESP block: 1x1 reduction, dilated pyramid, optional residual connection, then BR."""

    def __init__(self, n_in: int, n_out: int, residual: bool = True):
        super().__init__(n_in, n_out, reduce_k=1, reduce_stride=1)
        if residual and n_in != n_out:
            raise ValueError(f"a residual ESP block needs n_in == n_out, got {n_in} -> {n_out}")
        self.residual = residual
        self.bn = BR(n_out)

    def forward(self, x):
        y = self.pyramid(x)
        if self.residual:
            y = y + x
        return self.bn(y)


class StridedESPBlock(_SpatialPyramid):
    """Down-sampling ESP block: 3x3 stride-2 reduction, never residual, ends in BatchNorm + PReLU."""

    def __init__(self, n_in: int, n_out: int):
        super().__init__(n_in, n_out, reduce_k=3, reduce_stride=2)
        self.bn = nn.BatchNorm2d(n_out, eps=BN_EPS)
        self.act = nn.PReLU(n_out)

    def forward(self, x):
        return self.act(self.bn(self.pyramid(x)))


class ImagePyramid(nn.Module):
    """Input reinforcement: the image down-sampled by ``k`` successive 3x3 stride-2 average pools."""

    def __init__(self, k: int):
        super().__init__()
        self.pools = nn.ModuleList(nn.AvgPool2d(3, stride=2, padding=1) for _ in range(k))

    def forward(self, x):
        for pool in self.pools:
            x = pool(x)
        return x


class ESPNetC(nn.Module):
    """ESPNet-C, the encoder: logits at 1/8 of the input resolution.

    ``features(x)`` returns the tensors the decoder reuses: (o0 at 1/2, c1 at 1/4, c2 at 1/8).
    """

    def __init__(self, p: int = 2, q: int = 8, classes: int = NUM_CLASSES):
        super().__init__()
        self.level1 = CBR(3, 16, 3, stride=2)
        self.sample1 = ImagePyramid(1)
        self.sample2 = ImagePyramid(2)
        self.b1 = BR(16 + 3)
        self.level2_0 = StridedESPBlock(16 + 3, 64)
        self.level2 = nn.ModuleList(ESPBlock(64, 64) for _ in range(p))
        self.b2 = BR(128 + 3)
        self.level3_0 = StridedESPBlock(128 + 3, 128)
        self.level3 = nn.ModuleList(ESPBlock(128, 128) for _ in range(q))
        self.b3 = BR(256)
        self.classifier = Conv(256, classes, 1)

    def features(self, x):
        o0 = self.level1(x)
        c0 = self.b1(torch.cat([o0, self.sample1(x)], 1))
        o1_0 = self.level2_0(c0)
        o1 = o1_0
        for block in self.level2:
            o1 = block(o1)
        c1 = self.b2(torch.cat([o1, o1_0, self.sample2(x)], 1))
        o2_0 = self.level3_0(c1)
        o2 = o2_0
        for block in self.level3:
            o2 = block(o2)
        c2 = self.b3(torch.cat([o2_0, o2], 1))   # the order differs from b2's on purpose (as trained)
        return o0, c1, c2

    def forward(self, x):
        return self.classifier(self.features(x)[2])


class ESPNet(nn.Module):
    """ESPNet: ESPNet-C plus the light decoder; logits at the input resolution."""

    def __init__(self, p: int = 2, q: int = 8, classes: int = NUM_CLASSES):
        super().__init__()
        self.encoder = ESPNetC(p, q, classes)
        self.level3_C = Conv(128 + 3, classes, 1)
        self.br = nn.BatchNorm2d(classes, eps=BN_EPS)
        self.conv = CBR(16 + classes, classes, 3)
        self.up_l3 = nn.Sequential(nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False))
        self.combine_l2_l3 = nn.Sequential(BR(2 * classes), ESPBlock(2 * classes, classes, residual=False))
        self.up_l2 = nn.Sequential(nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False), BR(classes))
        self.classifier = nn.ConvTranspose2d(classes, classes, 2, stride=2, bias=False)

    def forward(self, x):
        o0, c1, c2 = self.encoder.features(x)
        u3 = self.up_l3(self.br(self.encoder.classifier(c2)))            # 1/4
        u2 = self.up_l2(self.combine_l2_l3(torch.cat([self.level3_C(c1), u3], 1)))   # 1/2
        return self.classifier(self.conv(torch.cat([u2, o0], 1)))        # full resolution


@dataclass(frozen=True)
class CheckpointInfo:
    """What a checkpoint holds: ``variant`` "decoder" (ESPNet) or "encoder" (ESPNet-C), p, q, parameters."""

    path: str
    variant: str
    p: int
    q: int
    parameters: int

    @property
    def output_stride(self) -> int:
        return 1 if self.variant == "decoder" else 8


def _count_blocks(keys, prefix: str) -> int:
    pattern = re.compile(re.escape(prefix) + r"\.(\d+)\.")
    found = {int(m.group(1)) for k in keys if (m := pattern.match(k))}
    return max(found) + 1 if found else 0


def inspect_state_dict(state: dict, where: str = "weights") -> tuple[str, int, int]:
    """(variant, p, q) read from a state dict's keys; :class:`InputError` when it is no ESPNet."""
    keys = list(state)
    variant = "decoder" if any(k.startswith("encoder.") for k in keys) else "encoder"
    enc = "encoder." if variant == "decoder" else ""
    p = _count_blocks(keys, enc + "level2")
    q = _count_blocks(keys, enc + "level3")
    if enc + "level1.conv.weight" not in state or p == 0 or q == 0:
        raise InputError(where, "not an ESPNet / ESPNet-C state dict (no level1 / level2.N / level3.N keys)",
                         "pass one of the espnet_p_2_q_{3,5,8}.pth checkpoints, or use --model torchscript/onnx")
    return variant, p, q


def load_espnet(path, variant: str | None = None, device: str = "cpu"):
    """Build the network that matches the checkpoint at ``path`` and load it strictly.

    ``variant`` ("decoder" / "encoder"), when given, must agree with the checkpoint. Returns
    ``(model in eval mode on device, CheckpointInfo)``.
    """
    path = Path(path)
    state = read_state_dict(path, "pass --weights with the path of an espnet_p_2_q_N.pth")
    found, p, q = inspect_state_dict(state, str(path))
    state = {k: flush_subnormals(v) if isinstance(v, torch.Tensor) else v for k, v in state.items()}
    if variant is not None and variant != found:
        raise InputError(path, f"is an ESPNet {found} checkpoint, but --variant {variant} was asked for",
                         f"pass --variant {found} or the matching weight file")
    model = ESPNet(p, q) if found == "decoder" else ESPNetC(p, q)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        raise InputError(path, f"does not match ESPNet {found} p={p} q={q}: {str(exc).splitlines()[0][:200]}",
                         "pass an unmodified ESPNet checkpoint") from None
    n_params = sum(int(t.numel()) for t in model.parameters())
    model.eval().to(device)
    return model, CheckpointInfo(str(path), found, p, q, n_params)
