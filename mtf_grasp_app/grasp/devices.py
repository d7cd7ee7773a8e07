"""Which torch device a trainer uses: the ``device`` setting, checked and resolved.

A setting is one of ``auto`` (CUDA when torch sees a CUDA device, else the CPU), ``cpu``,
``cuda`` (the current CUDA device, normally 0) or ``cuda:N``. :func:`check_device_name` checks
the spelling without importing torch (the settings module must not import it);
:func:`resolve_device` imports torch and checks that the device exists on this machine, so a
request for a GPU the machine lacks stops before any training instead of failing inside it.

Where a model lives decides where its batches go (:mod:`mtf_grasp_app.grasp.training` moves each
batch to its model's device); :func:`loader_options` says whether pinned host memory pays off.
"""

from __future__ import annotations

import logging
import os
import re
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    import torch

__all__ = ["AUTO", "DEVICE_CHOICES", "DeviceUnavailable", "check_device_name", "loader_options", "resolve_device"]

logger = logging.getLogger(__name__)

AUTO = "auto"
#: What a ``device`` setting may be, for help texts and messages.
DEVICE_CHOICES = "auto, cpu, cuda, cuda:N"
_PATTERN = re.compile(r"auto|cpu|cuda(:\d+)?")


class DeviceUnavailable(ValueError):
    """The requested device does not exist on this machine (e.g. ``cuda`` without a CUDA GPU)."""


def check_device_name(name: str) -> str:
    """``name`` stripped and lower-cased when it is a valid device setting.

    Parameters
    ----------
    name : str
        ``auto``, ``cpu``, ``cuda`` or ``cuda:N``.

    Returns
    -------
    str
        The normalised name.

    Raises
    ------
    ValueError
        Any other value; the message lists the valid ones.
    """
    normalised = str(name).strip().lower()
    if not _PATTERN.fullmatch(normalised):
        raise ValueError(f"{name!r} is not a device; expected one of {DEVICE_CHOICES}")
    return normalised


def _no_cuda_reason() -> str:
    visible = os.environ.get("CUDA_VISIBLE_DEVICES")
    if visible is not None and not visible.strip():
        # Ray empties it for actors that asked for no GPU (Flower's simulation engine)
        return ("CUDA_VISIBLE_DEVICES is empty in this process (in a Flower simulation, give each robot a "
                "GPU share: federation config client-resources-num-gpus, mtf-grasp simulate --gpus-per-robot)")
    import torch

    if torch.version.cuda is None:
        return f"this torch ({torch.__version__}) is a CPU-only build"
    return "torch.cuda.is_available() is False (no CUDA device or driver)"


def resolve_device(name: str) -> torch.device:
    """The torch device that setting ``name`` means on this machine.

    Parameters
    ----------
    name : str
        A device setting (see :func:`check_device_name`).

    Returns
    -------
    torch.device
        ``cuda`` becomes ``cuda:<current device>``, so callers can compare devices.

    Raises
    ------
    ValueError
        ``name`` is not a device setting.
    DeviceUnavailable
        A CUDA device was asked for and torch sees none, or fewer than ``N + 1``.
    """
    import torch

    normalised = check_device_name(name)
    if normalised == "cpu":
        return torch.device("cpu")
    available = torch.cuda.is_available()
    if normalised == AUTO:
        device = torch.device("cuda", torch.cuda.current_device()) if available else torch.device("cpu")
        logger.debug("device auto -> %s", device)
        return device
    if not available:
        raise DeviceUnavailable(f"{normalised} requested, but this machine has no usable CUDA device: "
                                f"{_no_cuda_reason()}; use device = \"auto\" or \"cpu\"")
    count = torch.cuda.device_count()
    index = torch.cuda.current_device() if normalised == "cuda" else int(normalised.split(":")[1])
    if index >= count:
        raise DeviceUnavailable(f"{normalised} requested, but torch sees {count} CUDA device"
                                f"{'s' if count != 1 else ''} (cuda:0..cuda:{count - 1})")
    return torch.device("cuda", index)


def loader_options(device: torch.device) -> dict[str, bool]:
    """DataLoader options for batches bound to ``device``: pinned host memory for CUDA only.

    Pinned pages let the host-to-GPU copy run asynchronously (``non_blocking=True``); on the CPU
    pinning is pure cost, so CPU training is exactly what it was without a device setting.
    """
    return {"pin_memory": device.type == "cuda"}
