"""Device placement and mixed precision from configuration, shared by every recipe.

``device``: ``cpu``, ``cuda``, ``cuda:N`` or ``auto`` (CUDA when present; under torchrun each rank
takes the GPU of its local rank). ``amp``: ``none`` or ``bf16``; bf16 autocast covers the network
forwards only, the losses, log-probabilities and advantages are computed in float32.

Examples:
    >>> import torch
    >>> resolve_device("cpu")
    device(type='cpu')
    >>> with autocast(torch.device("cpu"), "none"):
    ...     y = torch.ones(2) * 2
    >>> y.dtype
    torch.float32
"""

from __future__ import annotations

import torch

AMP_MODES = ("none", "bf16")


def resolve_device(name: str, local_rank: int = 0, key: str = "device") -> torch.device:
    """The torch device a configuration value names; a clear error when CUDA is asked for and absent."""
    name = str(name)
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise RuntimeError(f"{key}={name} but CUDA is not available here")
        dev = torch.device("cuda", local_rank) if name == "cuda" else torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise ValueError(f"{key}={name}: this machine has CUDA devices 0..{torch.cuda.device_count() - 1}")
        return dev
    if name != "cpu":
        raise ValueError(f"{key} must be 'cpu', 'cuda', 'cuda:N' or 'auto', got {name!r}")
    return torch.device(name)


def check_amp(amp: str, key: str = "amp") -> str:
    if amp not in AMP_MODES:
        raise ValueError(f"{key} must be one of {AMP_MODES}, got {amp!r}")
    return amp


def autocast(device: torch.device, amp: str, key: str = "amp"):
    """bf16 autocast for network forwards (``amp=bf16``), a no-op context for ``amp=none``."""
    check_amp(amp, key)
    return torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=amp == "bf16")
