"""Run configuration: the keys of ``[tool.flwr.app.config]``, their defaults and their checks.

Flower passes the run config as a flat dict of kebab-case keys. :func:`load_settings` turns it into
a typed :class:`RunSettings`, and stops before any training with a :class:`ConfigError` naming the
key when a key is unknown or a value is invalid.
"""

from __future__ import annotations

import dataclasses
import math
import os
from collections.abc import Mapping
from dataclasses import dataclass, fields
from pathlib import Path

# Names and specs only, from the data layer's leaf module: no reader, cv2 or generator is loaded here.
from mtf_grasp_app.data.specs import (
    DATASETS,
    DEFAULT_GENERATOR_VERSION,
    DEFAULT_IMAGES,
    GENERATOR_VERSIONS,
    MAX_IMAGES,
    PARTITIONINGS,
    SPLITS,
    DataSpec,
    PartitionSpec,
)
from mtf_grasp_app.errors import ConfigError
from mtf_grasp_app.grasp.devices import check_device_name
from mtf_grasp_app.grasp.models import MODEL_NAMES
from mtf_grasp_app.grasp.optim import OPTIMIZERS
from strategies.aggregation import ROBUST_RULES
from strategies.claims import DEFAULT_MAX_NUM_EXAMPLES
from strategies.mtf_grasp import RELAYS
from strategies.ranking import GROUPINGS

__all__ = ["CHOICES", "ConfigError", "EVALUATIONS", "RunSettings", "STRATEGIES", "UNRECORDED_VALUES",
           "check_data_paths", "load_settings", "model_run_config", "recorded_settings", "settings_from_model"]

STRATEGIES = ("mtf-avg", "mtf-nova", "fedavg", "fednova")

#: What a key meant in a recorded run config (a results.json's, a checkpoint's, a model file's) written before
#: the key existed, where that differs from today's default: a file that records no synthetic-version read
#: version 1. The one spelling of that rule (applied by :func:`recorded_settings`).
UNRECORDED_VALUES: dict[str, object] = {"synthetic-version": 1}
EVALUATIONS = ("server", "robots")
# Each choice list is owned by the module that implements it; only the two above live here.
CHOICES = {
    "strategy": STRATEGIES,
    "dataset": DATASETS,
    "partitioning": PARTITIONINGS,
    "model": MODEL_NAMES,
    "split": SPLITS,
    "optimizer": OPTIMIZERS,
    "relay": RELAYS,
    "grouping": GROUPINGS,
    "evaluation": EVALUATIONS,
    "robust_aggregation": ("none", *ROBUST_RULES),
}


@dataclass(frozen=True)
class RunSettings:
    """Typed run configuration (field ``a_b`` is run-config key ``a-b``).

    The defaults are the paper's schedule: 7 robots, 10 rounds, e_t = 5, e_r = 15, j = 2,
    lambda 0.5 / 0.5.
    """

    strategy: str = "mtf-avg"
    num_server_rounds: int = 10
    top_epochs: int = 5
    low_epochs: int = 15
    local_epochs: int = 15
    num_top: int = 2
    lambda_dds: float = 0.5
    lambda_dqs: float = 0.5
    num_inner_rounds: int = 1
    relay: str = "client"
    grouping: str = "balanced"
    group_attribute: str = ""
    dataset: str = "synthetic"
    data_dir: str = ""
    categories: str = ""
    synthetic_images: int = DEFAULT_IMAGES
    synthetic_version: int = DEFAULT_GENERATOR_VERSION
    split: str = "image-wise"
    test_fraction: float = 0.1
    folds: int = 0
    fold: int = 0
    objects: str = ""
    partitioning: str = "quantity"
    beta: float = 0.5
    alpha: float = 0.5
    model: str = "grconvnet-lite"
    standardise_input: bool = False
    image_size: int = 48
    crop_size: int = 224
    batch_size: int = 8
    lr: float = 1e-3
    optimizer: str = "adam"
    momentum: float = 0.0
    augment: bool = True
    augment_mirror: bool = False
    seed: int = 0
    device: str = "auto"
    output_dir: str = "outputs"
    run_name: str = ""
    resume_from: str = ""
    initial_model: str = ""
    min_robots: int = 7
    min_updates: int = 1
    max_num_examples: int = DEFAULT_MAX_NUM_EXAMPLES
    robust_aggregation: str = "none"
    clip_norm: float = 0.0
    fednova_max_extrapolation: float = 1.0
    node_timeout: float = 120.0
    phase_timeout: float = 1800.0
    evaluate_robots: bool = True
    evaluation: str = "server"
    inject_fault: str = ""

    @property
    def is_mtf(self) -> bool:
        """Whether the strategy is one of the two multi-tier ones."""
        return self.strategy.startswith("mtf-")

    @property
    def robust(self) -> str | None:
        """The strategies' ``robust`` rule: None for ``robust-aggregation = "none"``."""
        return None if self.robust_aggregation == "none" else self.robust_aggregation

    @property
    def max_extrapolation(self) -> float | None:
        """The strategies' ``max_extrapolation`` (FedNova's bounded step): None for 0, the paper's step."""
        return self.fednova_max_extrapolation or None

    @property
    def aggregation(self) -> str:
        """``fedavg`` or ``fednova``, the rule of every tier."""
        return "fednova" if self.strategy.endswith("nova") else "fedavg"

    @property
    def data(self) -> DataSpec:
        """The dataset, its preprocessing and its held-out split (what ``load_data`` takes)."""
        return DataSpec(self.dataset, self.data_dir, self.categories, self.image_size, self.crop_size, self.split,
                        self.test_fraction, self.seed, self.synthetic_images, self.synthetic_version,
                        folds=self.folds, fold=self.fold, objects=self.objects)

    @property
    def partition(self) -> PartitionSpec:
        """How the training set is split over the robots."""
        return PartitionSpec(self.partitioning, self.beta, self.alpha, self.num_top, self.seed)

    def check_num_robots(self, num_robots: int) -> None:
        """Stop with a ConfigError when ``num-top`` does not fit ``num_robots`` robots."""
        if self.is_mtf and not 1 <= self.num_top < num_robots:
            raise ConfigError("num-top",
                              f"must be in [1, {num_robots - 1}] with {num_robots} robots, got {self.num_top}")
        if self.partitioning == "quantity" and not 1 <= self.num_top < num_robots:
            raise ConfigError("num-top", f"quantity skew needs 1 <= num-top < {num_robots}, got {self.num_top}")

    def check_trainable(self) -> None:
        """Stop with a ConfigError for a combination a new run must not train with.

        FedNova divides each update by ``||a_i||_1``, the sum of the coefficients its gradients
        enter with: exact for SGD with or without momentum, undefined for Adam's per-weight steps.
        Checked when a run starts (the ServerApp's pre-flight, the commands before Flower starts),
        not by :func:`load_settings`, so the results of runs made before the rule still load.
        """
        if self.aggregation == "fednova" and self.optimizer != "sgd":
            raise ConfigError("optimizer", f"{self.strategy} needs optimizer = \"sgd\" (FedNova's normaliser is "
                                           f"exact for SGD with or without momentum, not for {self.optimizer!r}); "
                                           "see docs/experiments.md, 'Why vanilla FedNova collapsed'")

    def to_run_config(self) -> dict[str, object]:
        """The settings as kebab-case run-config keys."""
        return {f.name.replace("_", "-"): getattr(self, f.name) for f in fields(self)}

    def replace(self, **changes: object) -> RunSettings:
        """A copy with some fields changed (validated again)."""
        return load_settings({**self.to_run_config(), **{k.replace("_", "-"): v for k, v in changes.items()}})


def _coerce(key: str, value: object, default: object) -> object:
    """Convert ``value`` to the type of ``default``, or raise ConfigError naming ``key``."""
    if isinstance(default, bool):
        if isinstance(value, bool):
            return value
        if isinstance(value, str) and value.lower() in ("true", "false"):
            return value.lower() == "true"
        raise ConfigError(key, f"expected true or false, got {value!r}")
    if isinstance(default, int):
        if isinstance(value, bool) or not isinstance(value, int | float) or int(value) != value:
            raise ConfigError(key, f"expected an integer, got {value!r}")
        return int(value)
    if isinstance(default, float):
        if isinstance(value, bool) or not isinstance(value, int | float):
            raise ConfigError(key, f"expected a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(key, f"expected a finite number, got {value!r}")
        return float(value)
    if not isinstance(value, str):
        raise ConfigError(key, f"expected a string, got {value!r}")
    return value


#: Largest accepted value of keys whose memory or time grows with them, and why that cap.
#: A value past a cap is a typo or a unit slip far more often than an experiment; each cap sits
#: well above the paper's schedule and what a 2-core laptop or one GPU can hold.
UPPER_BOUNDS: dict[str, int | float] = {
    # each input tensor is 4 x side^2 float32 per image and the networks' activations grow the
    # same way: 1024 px (Jacquard's native size) is already ~16 MiB per image and layer
    "image-size": 1024,
    # the crop is cut from the original image (Cornell 640x480, Jacquard 1024x1024) before resizing
    "crop-size": 2048,
    # one batch of 1024 images at 224 px is ~0.8 GiB of inputs alone, before activations
    "batch-size": 1024,
    # every inner round is one more wave of messages and local training per group
    "num-inner-rounds": 100,
    # epochs multiply the training time of every round (the paper uses 5 and 15)
    "top-epochs": 1000,
    "low-epochs": 1000,
    "local-epochs": 1000,
    # results.json and checkpoint.pt keep one entry per round
    "num-server-rounds": 10000,
    # a wait longer than a week is no bound at all (and huge floats overflow timer arithmetic)
    "node-timeout": 7 * 24 * 3600.0,
    "phase-timeout": 7 * 24 * 3600.0,
}


def _check_run_name(name: str) -> None:
    """``run-name`` is one plain folder name inside ``output-dir`` (empty: a generated name)."""
    if not name:
        return
    problem = None
    if not name.strip():
        problem = "is blank"
    elif name != name.strip():
        problem = "has surrounding spaces"
    elif "/" in name or "\\" in name or "\0" in name:
        problem = "contains a path separator"
    elif name in (".", ".."):
        problem = "is not a folder name"
    elif Path(name).is_absolute():
        problem = "is an absolute path"
    if problem is not None:
        raise ConfigError("run-name", f"{name!r} {problem}; it must be a plain folder name inside output-dir "
                                      "(letters, digits, '-', '_', '.'), e.g. \"mtf-avg-beta0.7\"")


def _check(s: RunSettings) -> None:
    for key, choices in CHOICES.items():
        value = getattr(s, key)
        if value not in choices:
            raise ConfigError(key.replace("_", "-"), f"{value!r} is not one of {', '.join(choices)}")
    positive = ("num_server_rounds", "num_top", "num_inner_rounds", "image_size", "crop_size",
                "batch_size", "min_robots", "min_updates")
    for key in positive:
        if getattr(s, key) < 1:
            raise ConfigError(key.replace("_", "-"), f"must be >= 1, got {getattr(s, key)}")
    for key in ("top_epochs", "low_epochs", "local_epochs"):
        if getattr(s, key) < 0:
            raise ConfigError(key.replace("_", "-"), f"must be >= 0, got {getattr(s, key)}")
    for key in ("beta", "alpha"):
        if not 0.0 <= getattr(s, key) <= 1.0:
            raise ConfigError(key, f"must be in [0, 1], got {getattr(s, key)}")
    if not 7 <= s.synthetic_images <= MAX_IMAGES:
        raise ConfigError("synthetic-images", f"must be in [7, {MAX_IMAGES}] (one image per class at least; "
                                              f"Cornell's ids are four digits), got {s.synthetic_images}")
    if s.synthetic_version not in GENERATOR_VERSIONS:
        raise ConfigError("synthetic-version", f"must be one of {', '.join(map(str, GENERATOR_VERSIONS))} (the "
                                               f"generator's label versions), got {s.synthetic_version}")
    if not 0.0 < s.test_fraction < 1.0:
        raise ConfigError("test-fraction", f"must be in (0, 1), got {s.test_fraction}")
    if s.folds == 1 or s.folds < 0:
        raise ConfigError("folds", f"must be 0 (one split: split, test-fraction) or >= 2, got {s.folds}")
    if not 0 <= s.fold < max(s.folds, 1):
        raise ConfigError("fold", f"must be in [0, folds - 1] = [0, {max(s.folds, 1) - 1}], got {s.fold}")
    for key in ("lambda_dds", "lambda_dqs"):
        if getattr(s, key) < 0:
            raise ConfigError(key.replace("_", "-"), f"must be >= 0, got {getattr(s, key)}")
    if s.lambda_dds + s.lambda_dqs == 0:
        raise ConfigError("lambda-dds", "lambda-dds and lambda-dqs cannot both be 0")
    if s.lr <= 0:
        raise ConfigError("lr", f"must be > 0, got {s.lr}")
    if not 0.0 <= s.momentum < 1.0:
        raise ConfigError("momentum", f"must be in [0, 1), got {s.momentum}")
    if s.image_size % 8:
        # every model maps a multiple of 8 back to its own size (the equivariant one pads inside)
        raise ConfigError("image-size", f"must be a multiple of 8, got {s.image_size}")
    try:
        check_device_name(s.device)  # whether this machine has it is checked where a model runs
    except ValueError as err:
        raise ConfigError("device", str(err)) from None
    if s.grouping == "attribute" and not s.group_attribute:
        raise ConfigError("group-attribute", "grouping 'attribute' needs a node attribute name")
    if s.is_mtf and s.num_top > s.min_robots:
        # MTFGrasp would refuse it too, but only after the robots connected
        raise ConfigError("num-top", f"must be <= min-robots ({s.min_robots}), got {s.num_top}")
    if s.max_num_examples < 1:
        raise ConfigError("max-num-examples", f"must be >= 1, got {s.max_num_examples}")
    if s.clip_norm < 0:
        raise ConfigError("clip-norm", f"must be >= 0 (0: the median of the update norms), got {s.clip_norm}")
    if s.clip_norm and s.robust_aggregation != "clip":
        raise ConfigError("clip-norm", f"only applies with robust-aggregation = \"clip\", got "
                                       f"{s.robust_aggregation!r}")
    if not (s.fednova_max_extrapolation == 0 or s.fednova_max_extrapolation >= 1):  # finite: _coerce checked
        raise ConfigError("fednova-max-extrapolation", f"must be >= 1 (or 0: the FedNova paper's step), got "
                                                       f"{s.fednova_max_extrapolation}")
    for key in ("node_timeout", "phase_timeout"):
        if getattr(s, key) <= 0:
            raise ConfigError(key.replace("_", "-"), f"must be > 0, got {getattr(s, key)}")
    for key, cap in UPPER_BOUNDS.items():
        value = getattr(s, key.replace("-", "_"))
        if value > cap:
            raise ConfigError(key, f"must be <= {cap:g}, got {value:g} (a cap against memory or time blow-ups)")
    _check_run_name(s.run_name)


def _check_paths(s: RunSettings) -> None:
    """The files the server itself reads (robots check their own data where they load it)."""
    if s.resume_from and not Path(s.resume_from).expanduser().exists():
        raise ConfigError("resume-from", f"checkpoint {s.resume_from} does not exist")
    if s.initial_model and not s.resume_from and not Path(s.initial_model).expanduser().exists():
        # its content is read and matched to the run where the model is built (federation/initial_model.py);
        # a resume starts from its checkpoint instead
        raise ConfigError("initial-model", f"model file {s.initial_model} does not exist")
    _check_output_dir(s.output_dir)
    if s.evaluation == "robots":
        return  # the server reads no dataset
    check_data_paths(s)


def check_data_paths(s: RunSettings) -> None:
    """Stop with a ConfigError unless the dataset's folder (``data-dir``) and ``categories`` file are there.

    Part of :func:`load_settings`' path checks; the commands that read the dataset themselves
    (``train-central``, ``partition``) call it alone, before loading anything.
    """
    if s.dataset != "synthetic" and not s.data_dir:
        raise ConfigError("data-dir", f"dataset {s.dataset!r} needs data-dir (the dataset folder)")
    if s.data_dir and not Path(s.data_dir).expanduser().is_dir():
        raise ConfigError("data-dir", f"folder {s.data_dir} does not exist")
    if s.categories and not Path(s.categories).expanduser().is_file():
        raise ConfigError("categories", f"file {s.categories} does not exist")
    if s.objects and not Path(s.objects).expanduser().is_file():
        raise ConfigError("objects", f"file {s.objects} does not exist")


def _check_output_dir(output_dir: str) -> None:
    """``output-dir`` is a folder this process can write into, or can be created as one.

    Checked by the server before any robot loads data, so a typo does not cost the robots'
    loading time and then fail with a raw ``NotADirectoryError``.
    """
    path = Path(output_dir).expanduser()
    existing = path
    while not existing.exists() and existing != existing.parent:
        existing = existing.parent
    if not existing.is_dir():
        what = "is a file" if existing == path else f"cannot be created: {existing} is a file"
        raise ConfigError("output-dir", f"{output_dir} {what}, not a folder")
    if not os.access(existing, os.W_OK | os.X_OK):
        where = "" if existing == path else f" (its nearest existing folder {existing})"
        raise ConfigError("output-dir", f"{output_dir}{where} is not writable by this process")


def load_settings(run_config: Mapping[str, object], check_paths: bool = True) -> RunSettings:
    """Validate a Flower run config and return typed settings.

    Parameters
    ----------
    run_config : mapping
        ``context.run_config`` (kebab-case keys). Missing keys take the defaults.
    check_paths : bool
        Check that the files the server reads exist (``resume-from``, and with
        ``evaluation = "server"`` the dataset). Robots pass False: a robot reads the data its
        node config names, and the server's paths need not exist on it.

    Raises
    ------
    ConfigError
        Naming the first unknown key or invalid value.
    """
    defaults = RunSettings()
    known = {f.name.replace("_", "-"): f.name for f in fields(RunSettings)}
    values: dict[str, object] = {}
    for key, value in run_config.items():
        if key not in known:
            raise ConfigError(key, f"unknown key; known keys: {', '.join(sorted(known))}")
        name = known[key]
        values[name] = _coerce(key, value, getattr(defaults, name))
    settings = dataclasses.replace(defaults, **values)
    _check(settings)
    if check_paths:
        _check_paths(settings)
    return settings


def recorded_settings(run_config: Mapping[str, object]) -> RunSettings:
    """The settings of a recorded run config (a results.json's, a checkpoint's, a model file's).

    A key the record lacks was written before the key existed: it takes :data:`UNRECORDED_VALUES`,
    else today's default. Paths are not checked (the record may come from another machine).

    Raises
    ------
    ConfigError
        Naming the first recorded key this version does not know or whose value it refuses.
    """
    return load_settings({**UNRECORDED_VALUES, **run_config}, check_paths=False)


#: Model-file format 1 (no ``config``): its snake-case fields and the run-config key each recorded.
_FORMAT_1_FIELDS = {"model": "model", "image_size": "image-size", "crop_size": "crop-size",
                    "standardise_input": "standardise-input", "dataset": "dataset",
                    "synthetic_version": "synthetic-version", "strategy": "strategy", "rounds": "num-server-rounds",
                    "split": "split", "test_fraction": "test-fraction", "seed": "seed"}


def model_run_config(meta: Mapping[str, object]) -> dict[str, object]:
    """The run-config keys and values a model file records (its fields as ``load_model`` returns them).

    A format-2 file holds the run config whole (``config``). A format-1 file recorded a few keys as
    snake-case fields; a field there holding None said the key did not apply (``crop_size``: whole
    images; ``synthetic_version``: a data-dir set, not the built-in one), so the key gets today's default.
    """
    config = meta.get("config")
    if isinstance(config, Mapping):
        return dict(config)
    defaults = RunSettings().to_run_config()
    return {key: defaults[key] if meta[field] is None else meta[field]
            for field, key in _FORMAT_1_FIELDS.items() if field in meta}


def settings_from_model(meta: Mapping[str, object]) -> RunSettings:
    """The settings a model file's model was trained with: :func:`recorded_settings` of :func:`model_run_config`.

    Raises
    ------
    ConfigError
        A recorded key or value this version refuses (the caller names the file).
    """
    return recorded_settings(model_run_config(meta))
