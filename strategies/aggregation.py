"""Aggregation of model updates held in Flower ``ArrayRecord``s: FedAvg and FedNova.

All arithmetic runs in float64 and is cast back to each array's own dtype. Integer arrays (such as
BatchNorm's ``num_batches_tracked``) are averaged with the same weights and rounded.

FedNova (Wang et al., NeurIPS 2020). Client ``i`` starts from ``x``, runs ``tau_i`` local steps and
returns ``x_i`` with its normaliser ``a_i = ||a_i||_1``. With ``p_i = n_i / sum n``::

    x_new = x + tau_eff * sum_i p_i * (x_i - x) / a_i,     tau_eff = sum_i p_i * a_i

This is a sum, not a normalised mean: dividing by ``sum_i p_i / a_i`` (what a weighted-average
helper does) would turn ``tau_eff`` into a harmonic mean and shrink the step. With equal ``a_i``
the update is exactly FedAvg's.

The weights FedNova gives the updates ``x_i - x`` sum to ``S = tau_eff * sum_i p_i / a_i >= 1``
(:func:`fednova_extrapolation`). Where local training saturates -- every client ends near one point
``x*`` whatever its step count -- the new model is ``x + S (x* - x)``, so the distance to ``x*`` is
multiplied by ``|1 - S|`` each round: it shrinks only while ``S < 2``. Under strong quantity skew at
fixed epochs ``S`` is 2-4 and FedNova diverges. ``max_extrapolation = K`` bounds the step: when
``S > K``, ``tau_eff`` becomes ``K / sum_i p_i / a_i`` (the direction ``sum_i p_i (x_i - x) / a_i``
is unchanged). FedNova's objective consistency holds for any ``tau_eff`` (it only sets the size of
the server step, Wang et al. 2020, Sec. 4); None keeps the paper's ``sum_i p_i a_i``.

Robust aggregation (opt-in, ``robust=`` of :func:`aggregate_updates`), for a tier in which one
client may send a poisoned model. Each rule combines the clients' updates ``d_i = x_i - x``
(FedNova: the normalised updates ``(x_i - x) / a_i``, then scaled by ``tau_eff``):

* ``"clip"`` — norm-bounded updates: every update whose L2 norm exceeds ``C`` is scaled down to
  ``C``, then the usual weighted mean is taken (Sun, Kairouz, Suresh, McMahan, "Can You Really
  Backdoor Federated Learning?", 2019). ``C`` is ``clip_norm`` when given, else the median of
  this aggregation's update norms, a data-driven threshold as in quantile-based adaptive clipping
  (Andrew, Thakkar, McMahan, Ramaswamy, "Differentially Private Learning with Adaptive Clipping",
  NeurIPS 2021): fewer than half the clients cannot raise it. Weights stay the sample counts.
* ``"median"`` — the coordinate-wise median of the updates (Yin, Chen, Ramchandran, Bartlett,
  "Byzantine-Robust Distributed Learning: Towards Optimal Statistical Rates", ICML 2018).
* ``"trimmed-mean"`` — the coordinate-wise trimmed mean of the same paper: per coordinate the
  ``k = ceil(trim_fraction * m)`` largest and smallest of the ``m`` values are dropped (at most
  ``(m - 1) // 2``, so a group of three keeps its median) and the rest averaged.

The median and the trimmed mean are unweighted: sample counts are what a client claims, and a
weighted median would hand a client that claims many samples the vote. They tolerate fewer than
half (median) or ``k`` (trimmed mean) poisoned clients among those aggregated together, so they
protect a tier only where it has at least three clients. Integer arrays (counters such as
BatchNorm's ``num_batches_tracked``) take the coordinate-wise median under every robust rule, and
do not count in the norms of ``"clip"``.
"""

from __future__ import annotations

import io
import math
from collections.abc import Sequence

import numpy as np
from flwr.app import Array, ArrayRecord

__all__ = [
    "weighted_average",
    "cast_like",
    "effective_steps",
    "check_max_extrapolation",
    "fednova_aggregate",
    "fednova_extrapolation",
    "fednova_normaliser",
    "check_update",
    "aggregate_updates",
    "AGGREGATIONS",
    "DEFAULT_TRIM_FRACTION",
    "ROBUST_RULES",
    "declared_problem",
    "model_problem",
    "robust_combine",
]

ROBUST_RULES = ("clip", "trimmed-mean", "median")
DEFAULT_TRIM_FRACTION = 0.2
_NUMPY_STYPE = "numpy.ndarray"  # flwr.common.constant.SType.NUMPY, the only stype Array.numpy() reads


def _as_float64(record: ArrayRecord) -> dict[str, np.ndarray]:
    return {key: array.numpy().astype(np.float64) for key, array in record.items()}


def _to_record(values: dict[str, np.ndarray], like: ArrayRecord) -> ArrayRecord:
    out = ArrayRecord()
    for key, reference in like.items():
        dtype = reference.numpy().dtype
        value = values[key]
        if np.issubdtype(dtype, np.integer):
            value = np.rint(value)
        # reshaped because ascontiguousarray makes a 0-d array (a BatchNorm counter) 1-d
        out[key] = Array(np.ascontiguousarray(value.astype(dtype)).reshape(tuple(reference.shape)))
    return out


def _proportions(weights: Sequence[float]) -> list[float]:
    if not weights:
        raise ValueError("nothing to aggregate: no updates")
    if any(w < 0 for w in weights) or sum(weights) <= 0:
        raise ValueError(f"aggregation weights must be >= 0 with a positive sum, got {list(weights)}")
    total = float(sum(weights))
    return [float(w) / total for w in weights]


def _inverse_steps(proportions: Sequence[float], normalisers: Sequence[float]) -> float:
    """``sum_i p_i / a_i`` over the clients that took a step (``a_i > 0``)."""
    return float(sum(p / a for p, a in zip(proportions, normalisers, strict=True) if a > 0))


def effective_steps(weights: Sequence[float], normalisers: Sequence[float],
                    max_extrapolation: float | None = None) -> float:
    """``tau_eff = sum_i p_i a_i`` with ``p_i = w_i / sum w``: the steps an aggregate stands for.

    With ``max_extrapolation = K``, FedNova's bounded step: ``K / sum_i p_i / a_i`` where that is
    smaller, i.e. where :func:`fednova_extrapolation` exceeds ``K`` (see the module docstring).
    The same arithmetic as :func:`aggregate_updates`, so a server can recompute what a relay reports.
    """
    proportions = _proportions(weights)
    tau_eff = float(sum(p * a for p, a in zip(proportions, normalisers, strict=True)))
    if max_extrapolation is None:
        return tau_eff
    check_max_extrapolation(max_extrapolation)
    inverse = _inverse_steps(proportions, normalisers)
    return tau_eff if inverse == 0 else min(tau_eff, max_extrapolation / inverse)


def check_max_extrapolation(max_extrapolation: float) -> float:
    """``max_extrapolation`` as a float, or ValueError: a real number ``>= 1`` (1 never extrapolates)."""
    if isinstance(max_extrapolation, bool) or not isinstance(max_extrapolation, (int, float)) \
            or not math.isfinite(max_extrapolation) or max_extrapolation < 1:
        raise ValueError(f"max_extrapolation must be a finite number >= 1 (or None), got {max_extrapolation!r}")
    return float(max_extrapolation)


def fednova_extrapolation(weights: Sequence[float], normalisers: Sequence[float]) -> float:
    """``S = tau_eff * sum_i p_i / a_i``: the sum of the weights FedNova gives the clients' updates.

    FedNova's new model is ``x + sum_i c_i (x_i - x)`` with ``c_i = p_i tau_eff / a_i``; FedAvg's
    ``c_i = p_i`` sum to 1. When every client took a step, ``S >= 1`` (the arithmetic mean of the
    ``a_i`` is at least their harmonic mean), with equality only when all took the same number.
    When local training saturates -- every client ends near the same point ``x*`` whatever its
    step count -- the aggregate lands at ``x + S (x* - x)``: ``S - 1`` beyond it, in the direction
    of the clients with the fewest steps. A client that took no step (``a_i = 0``) moves nothing
    but keeps its share ``p_i`` in ``tau_eff``, as in :func:`fednova_aggregate`. Under strong
    quantity skew at fixed epochs ``S`` is 2-4 (docs/experiments.md, "Why vanilla FedNova collapsed").
    """
    return effective_steps(weights, normalisers) * _inverse_steps(_proportions(weights), normalisers)


def cast_like(record: ArrayRecord, like: ArrayRecord) -> ArrayRecord:
    """``record``'s arrays in the dtypes of ``like``'s (same keys), integers rounded to the nearest.

    What Flower's own FedAvg loses: its ``aggregate_arrayrecords`` multiplies every array by a float
    weight, so an integer array (BatchNorm's ``num_batches_tracked``) comes back float64, and the
    next round's replies, int64 again, no longer match the global model's dtype.
    """
    return _to_record({key: array.numpy() for key, array in record.items()}, like)


def weighted_average(records: Sequence[ArrayRecord], weights: Sequence[float]) -> ArrayRecord:
    """FedAvg: the weighted mean ``sum_i p_i x_i`` with ``p_i = w_i / sum w``.

    Parameters
    ----------
    records : sequence of ArrayRecord
        Models with identical keys, shapes and dtypes.
    weights : sequence of float
        One non-negative weight per record (usually the sample count).

    Returns
    -------
    ArrayRecord
        The weighted mean, in the dtypes of ``records[0]``.
    """
    proportions = _proportions(weights)
    total: dict[str, np.ndarray] = {}
    for record, p in zip(records, proportions, strict=True):
        for key, value in _as_float64(record).items():
            total[key] = total[key] + p * value if key in total else p * value
    return _to_record(total, records[0])


def fednova_aggregate(
    reference: ArrayRecord,
    records: Sequence[ArrayRecord],
    weights: Sequence[float],
    normalisers: Sequence[float],
    max_extrapolation: float | None = None,
) -> tuple[ArrayRecord, float]:
    """FedNova: ``x + tau_eff * sum_i p_i (x_i - x) / a_i`` with ``tau_eff = sum_i p_i a_i``.

    Parameters
    ----------
    reference : ArrayRecord
        ``x``, the model every client started from.
    records : sequence of ArrayRecord
        ``x_i``, the clients' models after local training.
    weights : sequence of float
        ``n_i``, the clients' sample counts (normalised to ``p_i`` here).
    normalisers : sequence of float
        ``a_i = ||a_i||_1`` (the number of local steps for plain SGD; see
        :func:`fednova_normaliser`). A client that took no step (``a_i = 0``) contributes no
        change and no weight to ``tau_eff``.
    max_extrapolation : float, optional
        ``K >= 1``: ``tau_eff`` is lowered so that the weights of the updates sum to at most ``K``
        (:func:`effective_steps`). None (the default) is the FedNova paper's step.

    Returns
    -------
    tuple of (ArrayRecord, float)
        The new model and the ``tau_eff`` it applied.
    """
    proportions = _proportions(weights)
    if len(normalisers) != len(records):
        raise ValueError(f"{len(records)} updates but {len(normalisers)} normalisers")
    if any(a < 0 for a in normalisers):
        raise ValueError(f"FedNova normalisers must be >= 0, got {list(normalisers)}")
    base = _as_float64(reference)
    tau_eff = effective_steps(weights, normalisers, max_extrapolation)
    direction = {key: np.zeros_like(value) for key, value in base.items()}
    for record, p, a in zip(records, proportions, normalisers, strict=True):
        if a == 0:
            continue
        for key, value in _as_float64(record).items():
            direction[key] += (p / a) * (value - base[key])
    new = {key: base[key] + tau_eff * direction[key] for key in base}
    return _to_record(new, reference), tau_eff


def fednova_normaliser(
    num_steps: int, momentum: float = 0.0, proximal_mu_lr: float = 0.0
) -> float:
    """``||a_i||_1`` of a client that ran ``num_steps`` local steps.

    Plain SGD (and, as the usual approximation, Adam): ``tau``. Local momentum ``rho``:
    ``[tau - rho (1 - rho^tau) / (1 - rho)] / (1 - rho)``. Proximal term with
    ``alpha = lr * mu``: ``[1 - (1 - alpha)^tau] / alpha``.
    """
    tau = int(num_steps)
    if tau < 0:
        raise ValueError(f"num_steps must be >= 0, got {num_steps}")
    if momentum and proximal_mu_lr:
        raise ValueError("combine either momentum or a proximal term, not both")
    if momentum:
        rho = float(momentum)
        if not 0 < rho < 1:
            raise ValueError(f"momentum must be in (0, 1), got {momentum}")
        return (tau - rho * (1 - rho**tau) / (1 - rho)) / (1 - rho)
    if proximal_mu_lr:
        alpha = float(proximal_mu_lr)
        if not 0 < alpha < 1:
            raise ValueError(f"lr * mu must be in (0, 1), got {proximal_mu_lr}")
        return (1 - (1 - alpha) ** tau) / alpha
    return float(tau)


def declared_problem(key: str, reference: Array, candidate: Array) -> str | None:
    """Why ``candidate`` must not be decoded as an entry like ``reference``, or None.

    Everything here is read without decoding the array: its ``stype``, the shape and dtype its
    metadata declares, the shape and dtype its ``.npy`` header declares (a header of at most
    Numpy's 10,000 bytes), and its byte count, which must be the header plus exactly the
    reference's ``nbytes``. Decoding an entry that passes allocates no more than the reference
    does, so a header declaring 10^13 floats is refused before any memory is asked for it.
    """
    if candidate.stype != _NUMPY_STYPE:
        return f"array {key!r} has stype {candidate.stype!r}, expected {_NUMPY_STYPE!r}"
    if tuple(candidate.shape) != tuple(reference.shape):
        return f"array {key!r} has shape {tuple(candidate.shape)}, expected {tuple(reference.shape)}"
    if candidate.dtype != reference.dtype:
        return f"array {key!r} has dtype {candidate.dtype}, expected {reference.dtype}"
    data = candidate.data
    if not isinstance(data, bytes | bytearray | memoryview):
        return f"array {key!r} holds {type(data).__name__}, not bytes"
    stream = io.BytesIO(data)
    try:
        version = np.lib.format.read_magic(stream)
        if version == (1, 0):
            shape, _, dtype = np.lib.format.read_array_header_1_0(stream)
        elif version == (2, 0):
            shape, _, dtype = np.lib.format.read_array_header_2_0(stream)
        else:
            return f"array {key!r} has .npy format version {version}, expected 1.0 or 2.0"
    except (ValueError, TypeError, SyntaxError) as err:
        return f"array {key!r} has no readable .npy header ({str(err).splitlines()[0][:120]})"
    expected_dtype = np.dtype(reference.dtype)
    if tuple(shape) != tuple(reference.shape) or dtype != expected_dtype:
        return (f"array {key!r} declares shape {tuple(shape)} and dtype {dtype} in its .npy header, expected "
                f"{tuple(reference.shape)} and {expected_dtype}")
    expected_bytes = stream.tell() + math.prod(reference.shape) * expected_dtype.itemsize
    if len(data) != expected_bytes:
        return f"array {key!r} is {len(data)} bytes, expected {expected_bytes}"
    return None


def _values_problem(key: str, values: np.ndarray, max_abs_weight: float | None) -> str | None:
    if not np.issubdtype(values.dtype, np.floating):
        return None
    if not np.isfinite(values).all():
        return f"array {key!r} holds NaN or Inf"
    if max_abs_weight is not None and values.size and (largest := float(np.abs(values).max())) > max_abs_weight:
        return f"array {key!r} holds values up to {largest:.3g}, beyond the bound {max_abs_weight:g}"
    return None


def check_update(reference: ArrayRecord, candidate: ArrayRecord, max_abs_weight: float | None = None) -> str | None:
    """Return why ``candidate`` cannot be aggregated with ``reference``, or None if it can.

    A usable update has exactly the reference's keys, and per key the same stype, shape and dtype
    (checked before decoding, see :func:`declared_problem`), and only finite floating-point
    values, of magnitude at most ``max_abs_weight`` when it is given.
    """
    if list(candidate.keys()) != list(reference.keys()):
        missing = sorted(set(reference.keys()) - set(candidate.keys()))
        extra = sorted(set(candidate.keys()) - set(reference.keys()))
        if missing or extra:
            return f"wrong keys (missing {missing[:3]}, unexpected {extra[:3]})"
    for key, ref in reference.items():
        candidate_array = candidate[key]
        if not isinstance(candidate_array, Array):
            return f"entry {key!r} is a {type(candidate_array).__name__}, not an Array"
        if (problem := declared_problem(key, ref, candidate_array)) is not None:
            return problem
        if (problem := _values_problem(key, candidate_array.numpy(), max_abs_weight)) is not None:
            return problem
    return None


def model_problem(model: ArrayRecord, max_abs_weight: float | None = None) -> str | None:
    """Why a newly aggregated model must not become the global model (NaN, Inf, too large), or None."""
    for key, array in model.items():
        if (problem := _values_problem(key, array.numpy(), max_abs_weight)) is not None:
            return problem
    return None


AGGREGATIONS = ("fedavg", "fednova")


def _trim_count(num_values: int, trim_fraction: float) -> int:
    """Values dropped at each end per coordinate: ``ceil(trim_fraction * m)``, keeping at least one."""
    return min(math.ceil(trim_fraction * num_values), (num_values - 1) // 2)


def robust_combine(
    updates: Sequence[dict[str, np.ndarray]],
    proportions: Sequence[float],
    rule: str,
    float_keys: set[str],
    clip_norm: float | None = None,
    trim_fraction: float = DEFAULT_TRIM_FRACTION,
) -> dict[str, np.ndarray]:
    """Combine float64 updates by a robust ``rule`` (see the module docstring).

    Parameters
    ----------
    updates : sequence of dict of str to ndarray
        One update per client (``x_i - x``, or FedNova's normalised update), all with the same keys.
    proportions : sequence of float
        The clients' weights ``p_i`` (used by ``"clip"`` only).
    rule : {"clip", "trimmed-mean", "median"}
        The robust rule.
    float_keys : set of str
        The keys of floating-point arrays; other keys take the coordinate-wise median.
    clip_norm : float, optional
        ``"clip"``'s threshold; None takes the median of the updates' norms.
    trim_fraction : float (default: 0.2)
        ``"trimmed-mean"``'s share of values dropped at each end.

    Returns
    -------
    dict of str to ndarray
        The combined update.
    """
    if rule not in ROBUST_RULES:
        raise ValueError(f"robust must be one of {ROBUST_RULES}, got {rule!r}")
    if not updates:
        raise ValueError("nothing to aggregate: no updates")
    keys = list(updates[0])
    combined: dict[str, np.ndarray] = {}
    for key in keys:
        if key not in float_keys or rule == "median":
            combined[key] = np.median(np.stack([u[key] for u in updates]), axis=0)
        elif rule == "trimmed-mean":
            values = np.sort(np.stack([u[key] for u in updates]), axis=0)
            k = _trim_count(len(updates), trim_fraction)
            combined[key] = values[k:len(updates) - k].mean(axis=0)
    if rule == "clip":
        norms = [math.sqrt(sum(float(np.sum(u[key] ** 2)) for key in keys if key in float_keys)) for u in updates]
        bound = float(np.median(norms)) if clip_norm is None else float(clip_norm)
        scales = [1.0 if norm <= bound else bound / norm for norm in norms]
        for key in keys:
            if key in float_keys:
                combined[key] = sum(p * s * u[key] for u, p, s in zip(updates, proportions, scales, strict=True))
    return combined


def _robust_aggregate(
    reference: ArrayRecord,
    records: Sequence[ArrayRecord],
    weights: Sequence[float],
    normalisers: Sequence[float],
    aggregation: str,
    robust: str,
    clip_norm: float | None,
    trim_fraction: float,
    max_extrapolation: float | None,
) -> tuple[ArrayRecord, float]:
    """:func:`aggregate_updates` with a robust rule in place of the weighted sum."""
    proportions = _proportions(weights)
    if len(normalisers) != len(records):
        raise ValueError(f"{len(records)} updates but {len(normalisers)} normalisers")
    tau_eff = effective_steps(weights, normalisers, max_extrapolation if aggregation == "fednova" else None)
    base = _as_float64(reference)
    float_keys = {key for key, array in reference.items() if np.issubdtype(np.dtype(array.dtype), np.floating)}
    deltas = [{key: value - base[key] for key, value in _as_float64(record).items()} for record in records]
    if aggregation == "fednova":
        # clients that took no step have no direction: they are left out of the combination, as
        # their zero term is in FedNova's sum; counters are combined as they are
        moved = [i for i, a in enumerate(normalisers) if a > 0]
        if not moved:
            return _to_record(base, reference), tau_eff
        scaled = [{key: (d / normalisers[i] if key in float_keys else d) for key, d in deltas[i].items()}
                  for i in moved]
        direction = robust_combine(scaled, [proportions[i] for i in moved], robust, float_keys, clip_norm,
                                   trim_fraction)
        new = {key: base[key] + (tau_eff * direction[key] if key in float_keys else direction[key]) for key in base}
    elif aggregation == "fedavg":
        step = robust_combine(deltas, proportions, robust, float_keys, clip_norm, trim_fraction)
        new = {key: base[key] + step[key] for key in base}
    else:
        raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
    return _to_record(new, reference), tau_eff


def aggregate_updates(
    reference: ArrayRecord,
    records: Sequence[ArrayRecord],
    weights: Sequence[float],
    normalisers: Sequence[float],
    aggregation: str,
    robust: str | None = None,
    clip_norm: float | None = None,
    trim_fraction: float = DEFAULT_TRIM_FRACTION,
    max_extrapolation: float | None = None,
) -> tuple[ArrayRecord, float]:
    """Aggregate models that all started from ``reference``, by FedAvg or FedNova.

    Returns the aggregate and the effective number of steps ``tau_eff = sum_i p_i a_i`` it stands
    for (the same for both rules), which a relaying tier adds to its own steps. ``robust``
    (``"clip"``, ``"trimmed-mean"`` or ``"median"``, see the module docstring) replaces the
    weighted sum of the updates by a robust combination; None (the default) is the plain rule.
    ``max_extrapolation`` bounds FedNova's step (:func:`fednova_aggregate`; FedAvg's weights
    always sum to 1, so it changes nothing there).
    """
    if robust is not None:
        return _robust_aggregate(reference, records, weights, normalisers, aggregation, robust, clip_norm,
                                 trim_fraction, max_extrapolation)
    if aggregation == "fednova":
        return fednova_aggregate(reference, records, weights, normalisers, max_extrapolation)
    if aggregation == "fedavg":
        return weighted_average(records, weights), effective_steps(weights, normalisers)
    raise ValueError(f"aggregation must be one of {AGGREGATIONS}, got {aggregation!r}")
