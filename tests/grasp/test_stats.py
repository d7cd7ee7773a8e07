"""Confidence intervals of an accuracy: Wilson for k of n, Student's t over folds or seeds, by hand."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest

from mtf_grasp_app.grasp.stats import (
    describe_share,
    few_images_note,
    mean_interval,
    normal_quantile,
    t_quantile,
    wilson_interval,
)

Z = 1.959963984540054  # the standard normal's 97.5 % quantile


def test_normal_quantile_of_a_two_sided_95_percent_interval():
    assert normal_quantile(0.975) == pytest.approx(Z, abs=1e-12)
    assert normal_quantile(0.5) == pytest.approx(0.0, abs=1e-12)
    assert normal_quantile(0.025) == pytest.approx(-Z, abs=1e-12)


def test_wilson_interval_of_16_of_51_by_hand():
    # p = 16/51 = 0.313725, z²/n = 3.841459/51 = 0.075323
    # centre = (p + z²/2n) / (1 + z²/n) = 0.351386 / 1.075323 = 0.326773
    # half = z·sqrt(p(1-p)/n + z²/4n²) / (1 + z²/n) = 1.959964·sqrt(0.00422161 + 0.00036923) / 1.075323 = 0.123497
    low, high = wilson_interval(16, 51)
    assert (round(low, 3), round(high, 3)) == (0.203, 0.450)
    assert low == pytest.approx(0.326773 - 0.123497, abs=2e-6)
    assert high == pytest.approx(0.326773 + 0.123497, abs=2e-6)


def test_wilson_interval_at_no_success_and_all_successes():
    # k = 0: the low end is 0 and the high end z²/(n + z²); k = n mirrors it
    assert wilson_interval(0, 10) == (0.0, pytest.approx(Z**2 / (10 + Z**2)))
    assert wilson_interval(10, 10) == (pytest.approx(10 / (10 + Z**2)), 1.0)
    assert wilson_interval(0, 10)[1] == pytest.approx(0.2775, abs=1e-4)
    low, high = wilson_interval(1, 1)
    assert high == 1.0 and low == pytest.approx(1 / (1 + Z**2))


def test_wilson_interval_is_symmetric_and_narrows_with_more_images():
    for k, n in ((3, 20), (7, 12), (40, 88)):
        low, high = wilson_interval(k, n)
        mirrored = wilson_interval(n - k, n)
        assert low == pytest.approx(1 - mirrored[1]) and high == pytest.approx(1 - mirrored[0])
        assert 0.0 <= low < k / n < high <= 1.0 or k in (0, n)
    widths = [wilson_interval(n // 2, n)[1] - wilson_interval(n // 2, n)[0] for n in (10, 40, 160)]
    assert widths[0] > widths[1] > widths[2]
    # at p = 1/2 the half-width is z·sqrt(1/4n + z²/4n²) / (1 + z²/n) = z / (2 sqrt(n + z²))
    assert widths == pytest.approx([Z / math.sqrt(n + Z**2) for n in (10, 40, 160)])


def test_wilson_interval_rejects_impossible_counts():
    with pytest.raises(ValueError, match="at least one trial"):
        wilson_interval(0, 0)
    with pytest.raises(ValueError, match="successes must be in 0..5, got 6"):
        wilson_interval(6, 5)
    with pytest.raises(ValueError, match="confidence"):
        wilson_interval(1, 5, confidence=1.0)


@pytest.mark.parametrize(("df", "table"), [(1, 12.706), (2, 4.303), (3, 3.182), (4, 2.776), (9, 2.262),
                                           (10, 2.228), (29, 2.045), (100, 1.984)])
def test_t_quantile_matches_the_printed_table(df: int, table: float):
    assert round(t_quantile(0.975, df), 3) == table
    assert t_quantile(0.025, df) == pytest.approx(-t_quantile(0.975, df))


def test_t_quantile_in_closed_form_for_one_and_two_degrees_of_freedom():
    # df = 1 is Cauchy: tan(pi (p - 1/2)); df = 2: (2p - 1) / sqrt(2 p (1 - p))
    for p in (0.6, 0.9, 0.975, 0.995):
        assert t_quantile(p, 1) == pytest.approx(math.tan(math.pi * (p - 0.5)), rel=1e-10)
        assert t_quantile(p, 2) == pytest.approx((2 * p - 1) / math.sqrt(2 * p * (1 - p)), rel=1e-10)
    with pytest.raises(ValueError, match="positive integer"):
        t_quantile(0.975, 0)


def test_mean_interval_of_three_folds_by_hand():
    # mean 0.8, s = 0.1, half = t(0.975, 2) · 0.1 / sqrt(3) = 4.302653 · 0.057735 = 0.248414
    mean, half, n = mean_interval([0.7, 0.8, 0.9])
    assert (mean, n) == (pytest.approx(0.8), 3)
    assert half == pytest.approx(0.248414, abs=1e-6)
    mean, half, n = mean_interval([0.5, float("nan"), 0.5, None])  # type: ignore[list-item]
    assert (mean, half, n) == (0.5, 0.0, 2)
    one = mean_interval([0.7])
    assert one[0] == 0.7 and math.isnan(one[1]) and one[2] == 1
    empty = mean_interval([])
    assert math.isnan(empty[0]) and math.isnan(empty[1]) and empty[2] == 0


def test_few_images_are_flagged_with_the_interval_half_width():
    # the widest interval 20 images give, at 10 of 20: 0.299 .. 0.701, ±20 points
    low, high = wilson_interval(10, 20)
    assert few_images_note(20) == f"n=20: ±{50 * (high - low):.0f} points; read with care" == (
        "n=20: ±20 points; read with care")
    assert few_images_note(12) == "n=12: ±25 points; read with care"  # 1.96 / (2 sqrt(12 + 3.84)) = 0.246
    assert few_images_note(29) != "" and few_images_note(30) == ""
    assert describe_share(16, 51) == "31.4% (16/51; 95% CI 20.3–45.0%)"
    # 10 images: 1.96 / (2 sqrt(10 + 3.84)) = 0.263, whatever the share
    assert describe_share(7, 10) == "70.0% (7/10; 95% CI 39.7–89.2%); n=10: ±26 points; read with care"
    assert describe_share(0, 10) == "0.0% (0/10; 95% CI 0.0–27.8%); n=10: ±26 points; read with care"


def test_the_module_loads_without_torch_or_numpy():
    code = ("import sys; import mtf_grasp_app.grasp.stats; "
            "print(sorted(m for m in ('torch', 'numpy', 'scipy') if m in sys.modules))")
    result = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, timeout=60)
    assert result.stdout.strip() == "[]"
