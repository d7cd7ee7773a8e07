"""How far a measured accuracy can be trusted: Wilson score intervals and t intervals over folds or seeds.

A grasp accuracy is ``k`` successes of ``n`` images. On the few hundred (or few dozen) images of a
real test set its uncertainty is as large as most differences between methods, so every figure
goes out with a 95 % interval:

* :func:`wilson_interval` — for one ``k / n``: the Wilson score interval, which, unlike the normal
  ("Wald") interval ``p ± z·sqrt(p(1-p)/n)``, stays inside [0, 1] and does not collapse to a point
  at ``k = 0`` or ``k = n``;
* :func:`mean_interval` — for the mean of a few values (one per fold or seed): Student's t interval
  ``mean ± t(n-1)·s/sqrt(n)``, with the sample standard deviation ``s`` (ddof = 1).

Only :mod:`math` is used (no torch, numpy or scipy): the report and the settings' layer may use it.
Student's t distribution function for an integer number of degrees of freedom has a closed form
(Abramowitz and Stegun 26.7.3-4), inverted here by bisection.
"""

from __future__ import annotations

import math
from collections.abc import Iterable

__all__ = [
    "CONFIDENCE",
    "FEW_IMAGES",
    "describe_share",
    "few_images_note",
    "mean_interval",
    "normal_quantile",
    "t_quantile",
    "wilson_interval",
]

#: The confidence of every interval the project prints.
CONFIDENCE = 0.95
#: Below this many images an accuracy is flagged "read with care": its 95 % interval may reach ±17 points or more.
FEW_IMAGES = 30

# Bisection to well below float64 resolution of the quantiles that matter (|x| < 1e3).
_BISECTION_STEPS = 200


def _check_confidence(confidence: float) -> None:
    if not 0.0 < confidence < 1.0:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")


def _bisect(cdf_minus_target, low: float, high: float) -> float:
    """The root of an increasing function on ``[low, high]`` (it changes sign there)."""
    for _ in range(_BISECTION_STEPS):
        middle = (low + high) / 2.0
        if middle in (low, high):
            break
        if cdf_minus_target(middle) < 0.0:
            low = middle
        else:
            high = middle
    return (low + high) / 2.0


def normal_quantile(probability: float) -> float:
    """The standard normal quantile: ``x`` with ``P(Z <= x) = probability`` (1.959964 for 0.975)."""
    _check_confidence(probability)
    return _bisect(lambda x: 0.5 * math.erfc(-x / math.sqrt(2.0)) - probability, -40.0, 40.0)


def _t_central_probability(t: float, df: int) -> float:
    """``P(|T| <= t)`` for Student's t with ``df`` (integer) degrees of freedom, ``t >= 0``."""
    theta = math.atan(t / math.sqrt(df))
    sin, cos = math.sin(theta), math.cos(theta)
    if df % 2 == 1:  # A&S 26.7.3: (2/pi) [theta + sin (cos + 2/3 cos^3 + ... + 2·4···(df-3)/(1·3···(df-2)) cos^(df-2))]
        term, series = cos, 0.0
        for power in range(1, df - 1, 2):  # the terms of cos^1 .. cos^(df-2)
            series += term
            term *= cos * cos * (power + 1) / (power + 2)
        return 2.0 / math.pi * (theta + sin * series)
    # A&S 26.7.4: sin [1 + 1/2 cos^2 + 1·3/(2·4) cos^4 + ... + 1·3···(df-3)/(2·4···(df-2)) cos^(df-2)]
    term, series = 1.0, 0.0
    for power in range(0, df - 1, 2):  # the terms of cos^0 .. cos^(df-2)
        series += term
        term *= cos * cos * (power + 1) / (power + 2)
    return sin * series


def t_quantile(probability: float, df: int) -> float:
    """Student's t quantile: ``x`` with ``P(T <= x) = probability`` for ``df`` degrees of freedom.

    Parameters
    ----------
    probability : float
        In ``(0, 1)``; 0.975 gives the factor of a two-sided 95 % interval (12.706 for ``df = 1``,
        2.776 for 4, 2.262 for 9).
    df : int
        Degrees of freedom, a positive integer (``n - 1`` for a mean of ``n`` values).

    Returns
    -------
    float
    """
    _check_confidence(probability)
    if isinstance(df, bool) or not isinstance(df, int) or df < 1:
        raise ValueError(f"degrees of freedom must be a positive integer, got {df!r}")
    if probability < 0.5:
        return -t_quantile(1.0 - probability, df)
    central = 2.0 * probability - 1.0  # P(|T| <= x)
    high = 1.0
    while _t_central_probability(high, df) < central:
        high *= 2.0
    return _bisect(lambda x: _t_central_probability(x, df) - central, 0.0, high)


def wilson_interval(successes: int, trials: int, confidence: float = CONFIDENCE) -> tuple[float, float]:
    """The Wilson score interval of a success share ``successes / trials``.

    ``(p + z²/2n ± z·sqrt(p(1-p)/n + z²/4n²)) / (1 + z²/n)`` with ``p = k/n`` and ``z`` the normal
    quantile of ``(1 + confidence) / 2``. At ``k = 0`` the low end is exactly 0 and at ``k = n`` the
    high end exactly 1.

    Parameters
    ----------
    successes : int
        ``k``, between 0 and ``trials``.
    trials : int
        ``n``, at least 1.
    confidence : float
        Default 0.95.

    Returns
    -------
    tuple of float
        ``(low, high)`` as fractions.
    """
    _check_confidence(confidence)
    if trials < 1:
        raise ValueError(f"a share needs at least one trial, got {trials}")
    if not 0 <= successes <= trials:
        raise ValueError(f"successes must be in 0..{trials}, got {successes}")
    z = normal_quantile((1.0 + confidence) / 2.0)
    p = successes / trials
    denominator = 1.0 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denominator
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denominator
    low = 0.0 if successes == 0 else max(0.0, centre - half)
    high = 1.0 if successes == trials else min(1.0, centre + half)
    return low, high


def mean_interval(values: Iterable[float], confidence: float = CONFIDENCE) -> tuple[float, float, int]:
    """Mean of the finite values and the half-width of Student's t interval around it.

    ``half = t((1 + confidence) / 2, n - 1) · s / sqrt(n)``, ``s`` the sample standard deviation
    (ddof = 1). The values are taken as independent draws (folds of one set are not quite: the
    interval is then a little too narrow; the pooled Wilson interval is the other view).

    Returns
    -------
    tuple
        ``(mean, half_width, n)``; the mean is nan without values, the half-width nan for fewer than two.
    """
    _check_confidence(confidence)
    finite = [float(v) for v in values if v is not None and math.isfinite(v)]
    n = len(finite)
    if n == 0:
        return float("nan"), float("nan"), 0
    mean = sum(finite) / n
    if n == 1:
        return mean, float("nan"), 1
    std = math.sqrt(sum((v - mean) ** 2 for v in finite) / (n - 1))
    return mean, t_quantile((1.0 + confidence) / 2.0, n - 1) * std / math.sqrt(n), n


def few_images_note(trials: int) -> str:
    """``"n=20: ±20 points; read with care"`` below :data:`FEW_IMAGES` images, else ``""``.

    The points are the widest 95 % Wilson interval ``trials`` images can give (at a share of 1/2):
    half-width ``z / (2 sqrt(n + z²))``, what any accuracy measured on them may be off by.
    """
    if trials >= FEW_IMAGES:
        return ""
    z = normal_quantile((1.0 + CONFIDENCE) / 2.0)
    half = z / (2.0 * math.sqrt(trials + z * z))
    return f"n={trials}: ±{100 * half:.0f} points; read with care"


def describe_share(successes: int, trials: int) -> str:
    """``"31.4% (16/51; 95% CI 20.3-45.0%)"``, with :func:`few_images_note` appended below 30 images."""
    low, high = wilson_interval(successes, trials)
    note = few_images_note(trials)
    text = (f"{100 * successes / trials:.1f}% ({successes}/{trials}; {100 * CONFIDENCE:.0f}% CI "
            f"{100 * low:.1f}–{100 * high:.1f}%)")
    return f"{text}; {note}" if note else text
