"""Optional dependencies of the segmentation package, imported only when a model needs them."""

from __future__ import annotations

from ..errors import MissingDependencyError


def require_torch(feature: str = "running a torch segmentation model"):
    """Import and return ``torch``; without it raise :class:`MissingDependencyError` with the install hint."""
    try:
        import torch
    except ImportError as exc:
        raise MissingDependencyError("torch", feature, extra="segment") from exc
    return torch

