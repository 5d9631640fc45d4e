"""What the ESPNet and ESPNetv2 implementations share: the conv / BatchNorm / PReLU blocks (checkpoint
keys ``<name>.conv`` / ``.bn`` / ``.act``), zeroing subnormal weights, and reading a checkpoint.

This module imports torch; it is imported only by :mod:`.espnet` and :mod:`.espnetv2`.
"""

from __future__ import annotations

import re
from pathlib import Path

from ..errors import InputError
from ._deps import require_torch

torch = require_torch("the ESPNet segmenters")
nn = torch.nn

BN_EPS = 1e-5      # torch's BatchNorm default (ESPNetv2); ESPNet's blocks pass their own eps


class CBR(nn.Module):
    """conv (no bias, padding (k-1)/2) -> BatchNorm -> PReLU(per channel)."""

    def __init__(self, n_in: int, n_out: int, k: int, stride: int = 1, groups: int = 1, eps: float = BN_EPS):
        super().__init__()
        self.conv = nn.Conv2d(n_in, n_out, k, stride=stride, padding=(k - 1) // 2, bias=False, groups=groups)
        self.bn = nn.BatchNorm2d(n_out, eps=eps)
        self.act = nn.PReLU(n_out)

    def forward(self, x):
        return self.act(self.bn(self.conv(x)))


class CB(nn.Module):
    """conv (no bias) -> BatchNorm."""

    def __init__(self, n_in: int, n_out: int, k: int, stride: int = 1, groups: int = 1, eps: float = BN_EPS):
        super().__init__()
        self.conv = nn.Conv2d(n_in, n_out, k, stride=stride, padding=(k - 1) // 2, bias=False, groups=groups)
        self.bn = nn.BatchNorm2d(n_out, eps=eps)

    def forward(self, x):
        return self.bn(self.conv(x))


class BR(nn.Module):
    """BatchNorm -> PReLU(per channel)."""

    def __init__(self, n: int, eps: float = BN_EPS):
        super().__init__()
        self.bn = nn.BatchNorm2d(n, eps=eps)
        self.act = nn.PReLU(n)

    def forward(self, x):
        return self.act(self.bn(x))


def flush_subnormals(t):
    """Zero float values below the smallest normal number (~1.2e-38 for float32).

    The authors' checkpoints hold thousands of subnormal weights (10 % of the ESPNet decoder's last
    3x3 conv); x86 CPUs compute with subnormals up to ~100x slower, which made that one conv take 40x
    longer than the rest of the network. Their contribution to any sum is below float32 rounding.
    """
    if not t.is_floating_point():
        return t
    return torch.where(t.abs() < torch.finfo(t.dtype).tiny, torch.zeros_like(t), t)


def read_state_dict(path, missing_fix: str = "pass --weights with the path of a checkpoint (.pth)") -> dict:
    """``torch.load(path, map_location="cpu", weights_only=True)`` with one-line errors; a pickled
    object (anything but tensors and containers) is refused by ``weights_only``. A checkpoint that
    wraps its weights as ``{"state_dict": ...}`` gives the inner dict."""
    path = Path(path)
    if not path.is_file():
        raise InputError(path, "weight file not found", missing_fix)
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a bad or unsafe file; the user's file is the cause
        text = str(exc)
        found = re.search(r"Unsupported global: GLOBAL (\S+)", text)
        if found:
            raise InputError(path, f"holds a pickled object ({found.group(1)}) that weights_only loading refuses",
                             "pass a plain state dict (torch.save(model.state_dict(), path))") from None
        detail = re.search(r"WeightsUnpickler error: \s*(.+)", text)
        first = detail.group(1).strip() if detail else (text.strip().splitlines() or [""])[0]
        raise InputError(path, f"cannot read as torch weights ({type(exc).__name__}: {first[:140]})",
                         "pass a state-dict checkpoint saved by torch") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(path, f"holds a {type(state).__name__}, not a state dict", "pass a state-dict checkpoint")
    return state
