"""What a robot may claim: the bounds and cross-checks every number it reports passes before use.

A robot reports scalars the server cannot observe: its sample count and DDS before the first
round, and with every training reply its sample count, step count and FedNova normaliser. Those
numbers weigh its update (``num-examples``), scale it (``normaliser``) or make it a top-level
robot (``dds``, ``num-examples``), so one robot that lies, or is broken, could otherwise steer the
whole federation. Each scalar is therefore checked on its own (a finite number, an integer where
it counts something, within its range) and against what the server already knows:

* ``0 <= num-examples <= max_num_examples``, an integer (ranking, training and evaluation replies);
* ``dds`` is 0 for a robot without samples and otherwise ``1 <= dds <= min(num_classes,
  num-examples)``: ``sum_c n_c / max_c n_c`` is at least 1, at most the number of classes the
  robot holds, and at most its sample count;
* a training reply's ``num-examples`` equals what the robot reported for the ranking;
* ``num-steps`` is an integer, ``epochs * ceil(num-examples / batch_size)`` when the batch size is
  known and at most ``epochs * num-examples`` (one step needs one sample) otherwise;
* the ``normaliser`` is finite, ``fednova_normaliser(num-steps, momentum)`` when the momentum is
  known, else 0 for no step and between 1 and ``MAX_MOMENTUM_GAIN * num-steps`` (local momentum up
  to 0.99) otherwise; a relayed group model's normaliser and sample count are recomputed by the
  server from the updates it forwarded.

A value that fails raises :class:`Implausible`, a ``ValueError`` naming the key, the value and the
bound, which the strategies record as that robot's failure of the round (or its exclusion from the
ranking). Nothing here can catch a lie that stays within the bounds (a robot holding 3 classes that
claims 7); what it bounds is how far one robot can move the federation.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass
from numbers import Integral, Real

from ._checks import check_integer, check_real
from .aggregation import fednova_normaliser
from .protocol import DDS, NORMALISER, NUM_EXAMPLES, NUM_STEPS

__all__ = [
    "DEFAULT_MAX_ABS_WEIGHT",
    "DEFAULT_MAX_CLASSES",
    "DEFAULT_MAX_NUM_EXAMPLES",
    "MAX_MOMENTUM_GAIN",
    "Implausible",
    "ReplyLimits",
    "TrainClaim",
    "check_evaluation_metrics",
    "check_report",
    "check_train_metrics",
    "reported_count",
    "reported_real",
]

DEFAULT_MAX_NUM_EXAMPLES = 1_000_000  # samples one robot may hold (Jacquard has 54k images)
DEFAULT_MAX_CLASSES = 1_000  # bound of a DDS when the number of classes is not known
DEFAULT_MAX_ABS_WEIGHT = 1e6  # largest |value| of a floating-point model entry
MAX_MOMENTUM_GAIN = 100.0  # ||a||_1 <= tau / (1 - rho) <= 100 tau for local momentum rho <= 0.99
_RELATIVE_TOLERANCE = 1e-9  # recomputed floats (normalisers) agree to rounding


class Implausible(ValueError):
    """A number a robot reported is present but cannot be true (a lie, or a broken robot)."""


@dataclass(frozen=True)
class ReplyLimits:
    """The bounds robots' reports are held to.

    Parameters
    ----------
    num_classes : int, optional
        Classes in the federation's dataset: a DDS above it is refused. None bounds the DDS by
        :data:`DEFAULT_MAX_CLASSES` (and always by the robot's own sample count).
    max_num_examples : int (default: :data:`DEFAULT_MAX_NUM_EXAMPLES`)
        Most training samples one robot may report.
    batch_size : int, optional
        The local mini-batch size, when every robot uses the same one: a reply's ``num-steps``
        must then be ``epochs * ceil(num-examples / batch_size)``. None checks only
        ``num-steps <= epochs * num-examples``.
    momentum : float, optional
        The local optimiser's momentum, when every robot uses the same one (0 for plain SGD or
        Adam): a reply's ``normaliser`` must then be ``fednova_normaliser(num-steps, momentum)``.
        None checks only ``1 <= normaliser <= MAX_MOMENTUM_GAIN * num-steps``.
    max_abs_weight : float or None (default: :data:`DEFAULT_MAX_ABS_WEIGHT`)
        Largest magnitude a floating-point entry of an update (and of the new global model) may
        have; None checks only that they are finite.
    """

    num_classes: int | None = None
    max_num_examples: int = DEFAULT_MAX_NUM_EXAMPLES
    batch_size: int | None = None
    momentum: float | None = None
    max_abs_weight: float | None = DEFAULT_MAX_ABS_WEIGHT

    def __post_init__(self) -> None:
        owner = type(self).__name__
        if self.num_classes is not None:
            check_integer(owner, "num_classes", self.num_classes, 1)
        check_integer(owner, "max_num_examples", self.max_num_examples, 1)
        if self.batch_size is not None:
            check_integer(owner, "batch_size", self.batch_size, 1)
        if self.momentum is not None:
            check_real(owner, "momentum", self.momentum, 0.0)
            if not self.momentum < 1.0:
                raise ValueError(f"{owner}: momentum must be < 1, got {self.momentum}")
        if self.max_abs_weight is not None:
            check_real(owner, "max_abs_weight", self.max_abs_weight, positive=True)

    @property
    def max_dds(self) -> float:
        """The largest DDS a robot may report."""
        return float(self.num_classes if self.num_classes is not None else DEFAULT_MAX_CLASSES)


@dataclass(frozen=True)
class TrainClaim:
    """What the server knows about a training reply before it reads it.

    Attributes
    ----------
    epochs : int, optional
        The epochs the message asked for (None: a reply that is not one robot's training).
    num_examples : int, optional
        The ``num-examples`` the reply must carry: the robot's ranking report, or a group's sum.
    normaliser : float, optional
        The ``normaliser`` the reply must carry (a relayed group model's, recomputed).
    source : str
        Where ``num_examples`` comes from, for the rejection's reason.
    """

    epochs: int | None = None
    num_examples: int | None = None
    normaliser: float | None = None
    source: str = "its ranking report"


def reported_count(name: str, value: object, maximum: float, bound: str = "its bound") -> int:
    """A reported count as an int; :class:`Implausible` unless an integer in ``0..maximum``.

    A float that holds an integer (``79.0``) is accepted: a MetricRecord keeps whatever number
    type the robot used. ``bound`` names ``maximum`` in the reason.
    """
    if isinstance(value, bool) or not isinstance(value, Real):
        raise Implausible(f"{name!r} must be a number, got {value!r} ({type(value).__name__})")
    if not math.isfinite(value):
        raise Implausible(f"{name!r} must be a finite number, got {value!r}")
    if not isinstance(value, Integral) and not float(value).is_integer():
        raise Implausible(f"{name!r} must be an integer, got {value!r}")
    if value < 0:
        raise Implausible(f"{name!r} must be >= 0, got {value!r}")
    if value > maximum:
        raise Implausible(f"{name!r} = {value!r} is above {bound} {maximum:g}")
    return int(value)


def reported_real(name: str, value: object, minimum: float, maximum: float) -> float:
    """A reported real number as a float; :class:`Implausible` unless finite in ``[minimum, maximum]``."""
    if isinstance(value, bool) or not isinstance(value, Real):
        raise Implausible(f"{name!r} must be a number, got {value!r} ({type(value).__name__})")
    number = float(value)
    if not math.isfinite(number):
        raise Implausible(f"{name!r} must be a finite number, got {value!r}")
    if not minimum <= number <= maximum:
        raise Implausible(f"{name!r} = {value!r} is outside [{minimum:g}, {maximum:g}]")
    return number


def check_report(num_examples: object, dds: object, limits: ReplyLimits) -> tuple[int, float]:
    """A ranking report's ``(num-examples, dds)``, checked; :class:`Implausible` names what is wrong."""
    count = reported_count(NUM_EXAMPLES, num_examples, limits.max_num_examples, "the bound max_num_examples =")
    score = reported_real(DDS, dds, 0.0, limits.max_dds)
    if count == 0 and score != 0:
        raise Implausible(f"{DDS!r} = {dds!r} with no training samples (a robot without data scores 0)")
    if count > 0 and score != 0 and not 1.0 <= score <= count * (1 + _RELATIVE_TOLERANCE):
        raise Implausible(f"{DDS!r} = {dds!r} is impossible with {count} samples (sum/max of class counts lies "
                          f"between 1 and the sample count)")
    return count, score


def check_evaluation_metrics(metrics: Mapping[str, object], limits: ReplyLimits, finite: bool = True) -> int:
    """An evaluation reply's ``num-examples``, checked, and with ``finite`` every other metric too.

    Evaluation metrics are averaged weighted by ``num-examples``, so one infinite or NaN value (or
    an unbounded count) would make the federation's figure meaningless: metrics that are to be
    averaged must be finite. A robot's own figures, reported as they are, may be NaN (a diverged
    local model): ``finite=False`` checks only the count. Raises :class:`Implausible` naming the
    metric; a missing ``num-examples`` is a ``ValueError`` too.
    """
    if NUM_EXAMPLES not in metrics:
        raise ValueError(f"metric {NUM_EXAMPLES!r} missing")
    count = reported_count(NUM_EXAMPLES, metrics[NUM_EXAMPLES], limits.max_num_examples,
                           "the bound max_num_examples =")
    if finite:
        for key, value in metrics.items():
            for item in value if isinstance(value, list) else [value]:
                reported_real(key, item, -math.inf, math.inf)
    return count


def _close(a: float, b: float) -> bool:
    return math.isclose(a, b, rel_tol=_RELATIVE_TOLERANCE, abs_tol=1e-12)


def check_train_metrics(metrics: Mapping[str, object], limits: ReplyLimits,
                        claim: TrainClaim | None = None) -> tuple[int, float]:
    """A training reply's ``(num-examples, normaliser)``, checked and cross-checked.

    ``normaliser`` falls back to ``num-steps`` (plain SGD) and then to 1, as the strategies read
    it. Raises :class:`Implausible` naming the key, the value and the bound it breaks; a missing
    ``num-examples`` is a ``ValueError`` too.
    """
    claim = claim or TrainClaim()
    if NUM_EXAMPLES not in metrics:
        raise ValueError(f"metric {NUM_EXAMPLES!r} missing")
    count = reported_count(NUM_EXAMPLES, metrics[NUM_EXAMPLES], limits.max_num_examples,
                           "the bound max_num_examples =")
    if claim.num_examples is not None and count != claim.num_examples:
        raise Implausible(f"{NUM_EXAMPLES!r} = {count} differs from {claim.source}, {claim.num_examples}")
    steps = None
    if NUM_STEPS in metrics:
        most = math.inf if claim.epochs is None else claim.epochs * count
        steps = reported_count(NUM_STEPS, metrics[NUM_STEPS], most, f"{claim.epochs} epochs x {count} samples =")
        if claim.epochs is not None and limits.batch_size is not None:
            expected = claim.epochs * math.ceil(count / limits.batch_size)
            if steps != expected:
                raise Implausible(f"{NUM_STEPS!r} = {steps} but {claim.epochs} epochs of {count} samples in batches "
                                  f"of {limits.batch_size} are {expected} steps")
    if NORMALISER in metrics:
        normaliser = reported_real(NORMALISER, metrics[NORMALISER], 0.0, math.inf)
        if steps is not None:
            _check_normaliser(normaliser, steps, limits)
        elif claim.epochs is not None and normaliser > MAX_MOMENTUM_GAIN * claim.epochs * count:
            raise Implausible(f"{NORMALISER!r} = {normaliser!r} is above {MAX_MOMENTUM_GAIN:g} x epochs x samples")
    else:
        normaliser = float(steps) if steps is not None else 1.0
    if claim.normaliser is not None and not _close(normaliser, claim.normaliser):
        raise Implausible(f"{NORMALISER!r} = {normaliser!r} differs from the {claim.normaliser!r} of the updates "
                          "it aggregates")
    return count, normaliser


def _check_normaliser(normaliser: float, steps: int, limits: ReplyLimits) -> None:
    """FedNova's ``||a||_1`` against the step count it was computed from."""
    if limits.momentum is not None:
        expected = fednova_normaliser(steps, momentum=limits.momentum)
        if not _close(normaliser, expected):
            raise Implausible(f"{NORMALISER!r} = {normaliser!r} but {steps} steps with momentum {limits.momentum} "
                              f"give {expected!r}")
        return
    if steps == 0 and normaliser != 0:
        raise Implausible(f"{NORMALISER!r} = {normaliser!r} after no step (must be 0)")
    if steps > 0 and not 1.0 <= normaliser <= MAX_MOMENTUM_GAIN * steps:
        raise Implausible(f"{NORMALISER!r} = {normaliser!r} is outside [1, {MAX_MOMENTUM_GAIN:g} x {steps}] for "
                          f"{steps} steps")
