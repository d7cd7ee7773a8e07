"""Model files: the one format of ``model.pt``, and safe, atomic torch file I/O.

Every ``model.pt`` — from ``mtf-grasp train-central``, from a federated run and on each robot after
delivery — is written by :func:`save_model` and read by :func:`load_model` (``mtf-grasp predict``
included). It is a dict:

* ``format``: :data:`MODEL_FORMAT`;
* ``config``: the run config the model was trained with, whole: every run-config key (kebab-case,
  as in ``[tool.flwr.app.config]``) with its value. :func:`mtf_grasp_app.settings.settings_from_model`
  turns it back into settings;
* ``model``: a name of :data:`mtf_grasp_app.grasp.models.MODEL_NAMES` (the config's ``model``);
* ``image_size``: the model input side in pixels (the config's ``image-size``);
* ``crop_size``: the side in original pixels of the square the inputs were cut from, or None when
  the whole image was resized instead (Jacquard). It is the crop the model's *inputs were made
  with*, not the configured ``crop-size`` a reader ignored: ``predict`` must cut the same crop;
* ``standardise_input``: whether the network standardises its input channels per image
  (:class:`mtf_grasp_app.grasp.models.common.StandardisedInput`; the config's ``standardise-input``);
* ``state_dict``: the weights, CPU tensors;
* any further facts about this file that are no run-config key (``epochs`` of train-central,
  ``test_accuracy``, the delivered ``run`` and ``robot``, ``initial_model_sha256``, ...): str, int,
  float, bool or None.

Format 1, still read, had no ``config``: a writer listed some run-config values as snake-case fields
(``dataset``, ``synthetic_version``, ``strategy``, ``rounds``, ``split``, ``test_fraction``, ``seed``)
beside the extra facts, and a file without ``standardise_input`` means False.

Every torch file of the project is read with ``torch.load(weights_only=True)`` through
:func:`load_torch_file`: only tensors and plain containers and values are unpickled, so a file that
carries a pickled callable or object is refused instead of run. Writes go through
:func:`atomic_write`: an interrupted write leaves the previous file, never half a file.
"""

from __future__ import annotations

import logging
import os
import pickle
import tempfile
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mtf_grasp_app.errors import DataError

if TYPE_CHECKING:
    import torch
    from torch import nn

__all__ = [
    "MODEL_FILE",
    "MODEL_FORMAT",
    "READABLE_FORMATS",
    "atomic_write",
    "load_model",
    "load_torch_file",
    "save_model",
    "save_torch_file",
]

logger = logging.getLogger(__name__)

#: Version of the ``model.pt`` layout described in the module docstring (2: the run config whole).
MODEL_FORMAT = 2
#: Layouts :func:`load_model` reads: 1 had no ``config``.
READABLE_FORMATS = (1, MODEL_FORMAT)
#: File name of a run's final model inside its folder.
MODEL_FILE = "model.pt"

_REQUIRED = ("format", "model", "image_size", "crop_size", "state_dict")
_STANDARDISE_INPUT = "standardise_input"
_CONFIG = "config"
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
            raise DataError(f"{path}: not a readable {what}, not a torch file") from None
        # torch's own messages quote the file (a byte, a pickled global's name): never repeated here,
        # since this message may travel to whoever submitted the run
        if "weights only load failed" in str(error).lower():
            raise DataError(
                f"{path}: refused: it holds Python objects that a safe (weights_only) load "
                f"does not run; an mtf-grasp {what} holds only tensors and plain values"
            ) from None
        raise DataError(f"{path}: not a readable {what}, corrupt or not a torch file") from None
    except _UNREADABLE as error:
        raise DataError(f"{path}: not a readable {what}, truncated or not a torch file "
                        f"({type(error).__name__})") from None


def _plain(name: str, values: Mapping[str, object]) -> None:
    """Refuse a value a weights-only load could not read back (anything but str, int, float, bool, None)."""
    odd = {k: type(v).__name__ for k, v in values.items() if not isinstance(v, _METADATA_TYPES)}
    if odd:
        raise ValueError(f"{name} values must be str, int, float, bool or None; got {odd}")


def save_model(
    path: str | Path,
    state_dict: Mapping[str, torch.Tensor],
    config: Mapping[str, object],
    *,
    input_crop_size: int | None,
    **extra: str | int | float | bool | None,
) -> Path:
    """Write a ``model.pt`` that :func:`load_model` (and ``mtf-grasp predict``) can rebuild.

    Parameters
    ----------
    path : str or Path
        The file, usually ``<folder>/model.pt``.
    state_dict : mapping of str to torch.Tensor
        The weights (moved to the CPU here).
    config : mapping
        The run config the model was trained with, every key
        (:meth:`mtf_grasp_app.settings.RunSettings.to_run_config`). Its ``model``, ``image-size``
        and ``standardise-input`` say how to rebuild and feed the network.
    input_crop_size : int or None
        Side of the crop the inputs were cut from, original pixels; None = whole images resized
        (:attr:`mtf_grasp_app.data.loading.DataSpec.input_crop_size`).
    **extra
        Facts about this file that are no run-config key (``epochs``, ``run``, ...), each a str,
        int, float, bool or None.

    Returns
    -------
    Path
        ``path``, written atomically.

    Raises
    ------
    ValueError
        A config without ``model`` or ``image-size``, a non-positive size, an extra key that
        shadows a field of the format, or a value of another type (it could not be read back with
        a weights-only load).
    """
    missing = [key for key in ("model", "image-size") if key not in config]
    if missing:
        raise ValueError(f"config lacks {', '.join(missing)}")
    image_size = config["image-size"]
    if not isinstance(image_size, int) or isinstance(image_size, bool) or image_size <= 0:
        raise ValueError(f"image-size must be a positive integer, got {image_size!r}")
    if input_crop_size is not None and int(input_crop_size) <= 0:
        raise ValueError(f"input_crop_size must be positive or None, got {input_crop_size}")
    clashes = sorted(set(extra) & {*_REQUIRED, _STANDARDISE_INPUT})
    if clashes:
        raise ValueError(f"extra fields may not set {', '.join(clashes)}")
    _plain("config", config)
    _plain("extra field", extra)
    payload = {
        "format": MODEL_FORMAT,
        _CONFIG: {str(key): value for key, value in config.items()},
        "model": str(config["model"]),
        "image_size": image_size,
        "crop_size": None if input_crop_size is None else int(input_crop_size),
        _STANDARDISE_INPUT: bool(config.get("standardise-input", False)),
        "state_dict": {key: tensor.detach().cpu() for key, tensor in state_dict.items()},
        **extra,
    }
    save_torch_file(path, payload)
    logger.debug("wrote %s (%s, %d px input)", path, payload["model"], image_size)
    return Path(path)


def _read_model_payload(path: Path) -> dict[str, Any]:
    payload = load_torch_file(path, "model file")
    missing = [k for k in _REQUIRED if k not in payload] if isinstance(payload, dict) else list(_REQUIRED)
    if missing == ["format"]:
        # model.pt of a federated run before the formats were unified: same fields, no format
        raise DataError(
            f"{path}: not an mtf-grasp checkpoint (missing format): a federated model.pt from an older "
            "mtf-grasp; resume its run (resume-from = its folder) to write it anew"
        )
    if missing:
        raise DataError(f"{path}: not an mtf-grasp checkpoint (missing {', '.join(missing)})")
    if payload["format"] not in READABLE_FORMATS:
        raise DataError(f"{path}: model file format {payload['format']}, this mtf-grasp reads "
                         f"{' and '.join(map(str, READABLE_FORMATS))}")
    if payload["format"] >= 2 and not isinstance(payload.get(_CONFIG), dict):
        raise DataError(f"{path}: not an mtf-grasp checkpoint (format {payload['format']} without its run config)")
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
        The model on the CPU and the file's other fields (``format``, ``config`` (format 2),
        ``model``, ``image_size``, ``crop_size``, ``standardise_input`` when the file has it, and
        the extra fields); :func:`mtf_grasp_app.settings.settings_from_model` reads them as settings.

    Raises
    ------
    FileNotFoundError
        No such file.
    ValueError
        A corrupt or foreign file, an unknown model name, or weights that do not fit the model;
        every message names the file.
    """
    from mtf_grasp_app.grasp.models import MODEL_NAMES, build_model

    path = Path(path).expanduser()
    if path.is_dir():
        path = path / MODEL_FILE
    payload = _read_model_payload(path)
    standardise_input = payload.get(_STANDARDISE_INPUT, False)
    if not isinstance(standardise_input, bool):
        raise DataError(f"{path}: {_STANDARDISE_INPUT} must be true or false, got a {type(standardise_input).__name__}")
    # what the file holds (its model name, its weights' names) is not quoted: the message may travel
    # to whoever submitted the run
    if payload["model"] not in MODEL_NAMES:
        raise DataError(f"{path}: names a model this mtf-grasp does not have (it has {', '.join(MODEL_NAMES)})")
    model = build_model(str(payload["model"]), standardise_input=standardise_input)
    try:
        model.load_state_dict(payload["state_dict"])
    except RuntimeError:
        raise DataError(f"{path}: its weights do not fit the network it names ({payload['model']}): other "
                        "layers or shapes; it was not written by save_model") from None
    model.eval()
    return model, {k: v for k, v in payload.items() if k != "state_dict"}
