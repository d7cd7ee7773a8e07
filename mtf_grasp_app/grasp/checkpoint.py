"""Model files: the one format of ``model.pt``, and safe, atomic torch file I/O.

Every ``model.pt`` — from ``mtf-grasp train-central`` and from a federated run — is written by
:func:`save_model` and read by :func:`load_model` (``mtf-grasp predict`` included). It is a dict:

* ``format``: :data:`MODEL_FORMAT`;
* ``model``: a name of :data:`mtf_grasp_app.grasp.models.MODEL_NAMES`;
* ``image_size``: the model input side in pixels;
* ``crop_size``: the side in original pixels of the square the inputs were cut from, or None when
  the whole image was resized instead (Jacquard). It is the crop the model's *inputs were made
  with*, not the configured value a reader ignored: ``predict`` must cut the same crop;
* ``standardise_input``: whether the network standardises its input channels per image
  (:class:`mtf_grasp_app.grasp.models.common.StandardisedInput`); a file without it predates the
  option and means False;
* ``state_dict``: the weights, CPU tensors;
* any further metadata (``dataset``, ``epochs``, ``strategy``, ...): str, int, float, bool or None.

Every torch file of the project is read with ``torch.load(weights_only=True)`` through
:func:`load_torch_file`: only tensors and plain containers and values are unpickled, so a file that
carries a pickled callable or object is refused instead of run. Writes go through
:func:`atomic_write`: an interrupted write leaves the previous file, never half a file.
"""

from __future__ import annotations

import logging
import os
import pickle
import re
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = [
    "MODEL_FILE",
    "MODEL_FORMAT",
    "atomic_write",
    "load_model",
    "load_torch_file",
    "save_model",
    "save_torch_file",
]

logger = logging.getLogger(__name__)

#: Version of the ``model.pt`` layout described in the module docstring.
MODEL_FORMAT = 1
#: File name of a run's final model inside its folder.
MODEL_FILE = "model.pt"

_REQUIRED = ("format", "model", "image_size", "crop_size", "state_dict")
_STANDARDISE_INPUT = "standardise_input"
_METADATA_TYPES = (str, int, float, bool, type(None))
# What torch.load raises, besides UnpicklingError, for an empty, truncated or non-torch file
# (EOFError for an empty one, RuntimeError for a broken zip archive, KeyError for other bytes).
_UNREADABLE = (EOFError, RuntimeError, KeyError, ValueError, IndexError)


def atomic_write(path: str | Path, write: Callable[[str], object]) -> Path:
    """Write ``path`` by calling ``write(tmp)`` on a temporary file beside it, then renaming it.

    Parameters
    ----------
    path : str or Path
        The file to (re)write; its folder is created.
    write : callable
        Writes the whole content to the temporary path it is given.

    Returns
    -------
    Path
        ``path``. On any error the previous file is untouched and the temporary one removed.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    os.close(fd)
    try:
        write(tmp)
        os.replace(tmp, path)  # atomic on POSIX and Windows within one folder
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)
    return path


def save_torch_file(path: str | Path, payload: Mapping[str, Any]) -> Path:
    """``torch.save`` ``payload`` to ``path`` atomically (see :func:`atomic_write`)."""
    import torch

    return atomic_write(path, lambda tmp: torch.save(dict(payload), tmp))


def load_torch_file(path: str | Path, what: str) -> Any:
    """``torch.load`` a file safely (``weights_only=True``, onto the CPU), with errors naming it.

    Parameters
    ----------
    path : str or Path
        The file.
    what : str
        What the file should be, for the messages (e.g. ``"model file"``).

    Returns
    -------
    Any
        The unpickled content.

    Raises
    ------
    FileNotFoundError
        ``path`` is not a file.
    ValueError
        The file is empty, truncated or not a torch file, or it holds Python objects that a
        weights-only load refuses (a pickled callable or class instance).
    """
    import torch

    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{what} not found: {path}")
    try:
        return torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as error:
        # a text file such as a JSON one is no pickle at all: its first byte is an unknown opcode
        if "unsupported operand" in str(error).lower():
            raise ValueError(f"{path}: not a readable {what}, not a torch file") from None
        if "weights only load failed" in str(error).lower():
            found = re.search(r"GLOBAL ([\w.]+)", str(error))
            culprit = f" ({found.group(1)})" if found else ""
            raise ValueError(
                f"{path}: refused: it holds Python objects{culprit} that a safe (weights_only) load "
                f"does not run; an mtf-grasp {what} holds only tensors and plain values"
            ) from None
        raise ValueError(f"{path}: not a readable {what}, corrupt or not a torch file ({error})") from error
    except _UNREADABLE as error:
        reason = str(error).splitlines()[0] if str(error) else type(error).__name__
        raise ValueError(f"{path}: not a readable {what}, truncated or not a torch file ({reason})") from error


def save_model(
    path: str | Path,
    model_name: str,
    state_dict: Mapping[str, torch.Tensor],
    image_size: int,
    crop_size: int | None,
    standardise_input: bool = False,
    **metadata: str | int | float | bool | None,
) -> Path:
    """Write a ``model.pt`` that :func:`load_model` (and ``mtf-grasp predict``) can rebuild.

    Parameters
    ----------
    path : str or Path
        The file, usually ``<folder>/model.pt``.
    model_name : str
        The network's name in :data:`mtf_grasp_app.grasp.models.MODEL_NAMES`.
    state_dict : mapping of str to torch.Tensor
        Its weights (moved to the CPU here).
    image_size : int
        Model input side, pixels.
    crop_size : int or None
        Side of the crop the inputs were cut from, original pixels; None = whole images.
    standardise_input : bool
        Whether the network was built with ``standardise_input`` (it must be rebuilt the same way).
    **metadata
        Further fields (``dataset``, ``epochs``, ...), each a str, int, float, bool or None.

    Returns
    -------
    Path
        ``path``, written atomically.

    Raises
    ------
    ValueError
        A non-positive size, a metadata key that shadows a required field, or a metadata value
        of another type (it could not be read back with a weights-only load).
    """
    if int(image_size) <= 0:
        raise ValueError(f"image_size must be positive, got {image_size}")
    if crop_size is not None and int(crop_size) <= 0:
        raise ValueError(f"crop_size must be positive or None, got {crop_size}")
    clashes = sorted(set(metadata) & {*_REQUIRED, _STANDARDISE_INPUT})
    if clashes:
        raise ValueError(f"metadata may not set {', '.join(clashes)}")
    odd = {k: type(v).__name__ for k, v in metadata.items() if not isinstance(v, _METADATA_TYPES)}
    if odd:
        raise ValueError(f"metadata values must be str, int, float, bool or None; got {odd}")
    payload = {
        "format": MODEL_FORMAT,
        "model": str(model_name),
        "image_size": int(image_size),
        "crop_size": None if crop_size is None else int(crop_size),
        _STANDARDISE_INPUT: bool(standardise_input),
        "state_dict": {key: tensor.detach().cpu() for key, tensor in state_dict.items()},
        **metadata,
    }
    save_torch_file(path, payload)
    logger.debug("wrote %s (%s, %d px input)", path, model_name, int(image_size))
    return Path(path)


def _read_model_payload(path: Path) -> dict[str, Any]:
    payload = load_torch_file(path, "model file")
    missing = [k for k in _REQUIRED if k not in payload] if isinstance(payload, dict) else list(_REQUIRED)
    if missing == ["format"]:
        # model.pt of a federated run before the formats were unified: same fields, no format
        raise ValueError(
            f"{path}: not an mtf-grasp checkpoint (missing format): a federated model.pt from an older "
            "mtf-grasp; resume its run (resume-from = its folder) to write it anew"
        )
    if missing:
        raise ValueError(f"{path}: not an mtf-grasp checkpoint (missing {', '.join(missing)})")
    if payload["format"] != MODEL_FORMAT:
        raise ValueError(f"{path}: model file format {payload['format']}, this mtf-grasp reads {MODEL_FORMAT}")
    return payload


def load_model(path: str | Path) -> tuple[nn.Module, dict[str, Any]]:
    """Rebuild the model saved by :func:`save_model`, in eval mode.

    Parameters
    ----------
    path : str or Path
        A ``model.pt``, or a run folder holding one.

    Returns
    -------
    tuple of nn.Module and dict
        The model on the CPU and the file's other fields (``format``, ``model``, ``image_size``,
        ``crop_size``, ``standardise_input`` when the file has it, and any metadata).

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        A corrupt or foreign file, an unknown model name, or weights that do not fit the model;
        every message names the file.
    """
    from mtf_grasp_app.grasp.models import build_model

    path = Path(path).expanduser()
    if path.is_dir():
        path = path / MODEL_FILE
    payload = _read_model_payload(path)
    standardise_input = payload.get(_STANDARDISE_INPUT, False)
    if not isinstance(standardise_input, bool):
        raise ValueError(f"{path}: {_STANDARDISE_INPUT} must be true or false, got {standardise_input!r}")
    try:
        model = build_model(str(payload["model"]), standardise_input=standardise_input)
    except ValueError as error:
        raise ValueError(f"{path}: {error}") from error
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError as error:
        raise ValueError(f"{path}: weights do not fit model {payload['model']!r}: {error}") from error
    model.eval()
    return model, {k: v for k, v in payload.items() if k != "state_dict"}
