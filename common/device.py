"""Pick the torch device: CUDA, then Apple MPS, then the CPU."""

from __future__ import annotations


def choose_device(preferred: str | None = None):
    """Return a ``torch.device``: ``preferred`` if given, else CUDA, MPS or CPU, first available."""
    import torch

    if preferred:
        return torch.device(preferred)
    if torch.cuda.is_available():
        return torch.device("cuda")
    mps = getattr(torch.backends, "mps", None)
    if mps is not None and mps.is_available():
        return torch.device("mps")
    return torch.device("cpu")
