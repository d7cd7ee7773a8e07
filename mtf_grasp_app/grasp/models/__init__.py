"""Grasp networks by name: a lazy registry that loads torch and a network only when it is built.

Every network maps an input ``(B, 4, S, S)`` RGB-D (channel 0 depth) to raw maps
``(B, 4, S, S)`` (quality, cos 2θ, sin 2θ, normalised width) for any ``S`` divisible by 8.

One network per module, each written from its published description (see docs/models.md):

* ``"grconvnet-lite"``: the CPU default, ``"grconvnet"`` at a quarter of the width (121,676
  parameters), :mod:`~mtf_grasp_app.grasp.models.grconvnet`;
* ``"ggcnn-lite"``: a narrower ``"ggcnn"`` (19,476 parameters), :mod:`~mtf_grasp_app.grasp.models.ggcnn`;
* ``"ggcnn"``: GG-CNN class (69,812 parameters), the same module;
* ``"grconvnet"``: GR-ConvNet class (~1.9 M parameters), :mod:`~mtf_grasp_app.grasp.models.grconvnet`;
* ``"equivariant"``: the paper's D4-equivariant net, :mod:`~mtf_grasp_app.grasp.models.equivariant`.

Importing this package loads neither torch nor any network, so the run settings can list
:data:`MODEL_NAMES` without paying torch's import; :func:`build_model` imports the one network
module it needs. Adding a model is one line in :data:`MODEL_REGISTRY`.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

if TYPE_CHECKING:
    from torch import nn

__all__ = ["MODEL_REGISTRY", "MODEL_NAMES", "build_model", "count_parameters"]

#: model name -> ``"module:attribute"`` of the factory taking the model's keyword arguments
MODEL_REGISTRY: dict[str, str] = {
    "grconvnet-lite": "mtf_grasp_app.grasp.models.grconvnet:grconvnet_lite",
    "ggcnn-lite": "mtf_grasp_app.grasp.models.ggcnn:ggcnn_lite",
    "ggcnn": "mtf_grasp_app.grasp.models.ggcnn:GGCNN",
    "grconvnet": "mtf_grasp_app.grasp.models.grconvnet:GRConvNet",
    "equivariant": "mtf_grasp_app.grasp.models.equivariant:EquivariantGraspNet",
}

#: Valid names for :func:`build_model`, the CPU default first.
MODEL_NAMES: tuple[str, ...] = tuple(MODEL_REGISTRY)


def build_model(name: str, standardise_input: bool = False, **kwargs: object) -> nn.Module:
    """Build a grasp network by name, importing its module on first use.

    Parameters
    ----------
    name : str
        One of :data:`MODEL_NAMES`.
    standardise_input : bool
        Wrap the network in :class:`~mtf_grasp_app.grasp.models.common.StandardisedInput`, which
        standardises each input channel per image (run config ``standardise-input``).
    **kwargs
        Passed to the model's constructor (e.g. ``in_channels``, ``channels``).

    Returns
    -------
    nn.Module
        Freshly initialised (seed torch first for reproducible weights).

    Raises
    ------
    ValueError
        For an unknown name (the message lists the valid ones), or when the network's module is
        missing (the message names its file).
    """
    try:
        target = MODEL_REGISTRY[name]
    except KeyError:
        raise ValueError(f"unknown model {name!r}; valid names: {', '.join(MODEL_NAMES)}") from None
    module_name, attribute = target.split(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as error:
        if error.name != module_name:
            raise  # the network's module exists but one of its own imports is missing
        path = module_name.replace(".", "/") + ".py"
        raise ValueError(f"model {name!r} needs {path} ({attribute}), which is missing") from error
    network = getattr(module, attribute)(**kwargs)
    if not standardise_input:
        return network
    from mtf_grasp_app.grasp.models.common import StandardisedInput

    return StandardisedInput(network)


def count_parameters(model: nn.Module, trainable_only: bool = True) -> int:
    """Number of (trainable) parameters of ``model``."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)
