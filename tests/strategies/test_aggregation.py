"""FedAvg and FedNova arithmetic on hand-computed cases."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord

from strategies.aggregation import (
    aggregate_updates,
    cast_like,
    check_update,
    effective_steps,
    fednova_aggregate,
    fednova_extrapolation,
    fednova_normaliser,
    weighted_average,
)


def rec(**arrays):
    return ArrayRecord({k: Array(np.asarray(v)) for k, v in arrays.items()})


def test_weighted_average_exact():
    out = weighted_average([rec(w=np.float32([1, 2])), rec(w=np.float32([3, 6]))], [1, 3])
    np.testing.assert_array_equal(out["w"].numpy(), np.float32([2.5, 5.0]))
    assert out["w"].numpy().dtype == np.float32


def test_integer_arrays_are_rounded_means():
    out = weighted_average([rec(n=np.int64(2)), rec(n=np.int64(5))], [1, 1])
    n = out["n"].numpy()
    assert n.dtype == np.int64 and n.item() == 4  # rint(3.5) = 4


def test_cast_like_restores_dtypes_and_rounds_integers():
    # What Flower's FedAvg returns for a model with a BatchNorm counter: everything float64
    flowers = rec(w=np.float64([0.25, -1.5]), n=np.float64(6.5), m=np.float64([2.4999, -0.6]))
    like = rec(w=np.float32([0, 0]), n=np.int64(0), m=np.int32([0, 0]))
    out = cast_like(flowers, like)
    assert {k: v.numpy().dtype for k, v in out.items()} == {"w": np.float32, "n": np.int64, "m": np.int32}
    np.testing.assert_array_equal(out["w"].numpy(), np.float32([0.25, -1.5]))
    assert out["n"].numpy().shape == () and out["n"].numpy().item() == 6  # rint: half to even
    np.testing.assert_array_equal(out["m"].numpy(), np.int32([2, -1]))


def test_fednova_two_clients_by_hand():
    x = rec(w=np.float64([0.0, 0.0]))
    x1 = rec(w=np.float64([2.0, 4.0]))  # tau_1 = 2, n_1 = 1
    x2 = rec(w=np.float64([6.0, 0.0]))  # tau_2 = 6, n_2 = 3
    out, tau_eff = fednova_aggregate(x, [x1, x2], [1, 3], [2, 6])
    # p = (1/4, 3/4); tau_eff = 1/4*2 + 3/4*6 = 5
    # direction = 1/4*(2,4)/2 + 3/4*(6,0)/6 = (0.25, 0.5) + (0.75, 0) = (1.0, 0.5)
    assert tau_eff == pytest.approx(5.0)
    np.testing.assert_allclose(out["w"].numpy(), [5.0, 2.5])
    # A normalised weighted mean of the scaled updates (the known porting mistake) would give
    # tau_eff' = 1 / (1/4/2 + 3/4/6) = 4 and w = (4.0, 2.0): this must differ.
    assert not np.allclose(out["w"].numpy(), [4.0, 2.0])


def test_fednova_equal_steps_is_fedavg():
    x = rec(w=np.float32([1, 1, 1]))
    updates = [rec(w=np.float32([2, 3, 4])), rec(w=np.float32([0, 1, -1])), rec(w=np.float32([5, 5, 5]))]
    nova, tau = fednova_aggregate(x, updates, [10, 20, 30], [7, 7, 7])
    avg = weighted_average(updates, [10, 20, 30])
    assert tau == pytest.approx(7)
    np.testing.assert_allclose(nova["w"].numpy(), avg["w"].numpy(), rtol=1e-6)


def test_fednova_client_without_steps():
    x = rec(w=np.float64([1.0]))
    out, tau = fednova_aggregate(x, [rec(w=np.float64([3.0])), rec(w=np.float64([1.0]))], [1, 1], [2, 0])
    # p = 1/2 each; tau_eff = 1; direction = 1/2 * 2/2 = 0.5
    assert tau == pytest.approx(1.0)
    np.testing.assert_allclose(out["w"].numpy(), [1.5])


def test_aggregate_updates_dispatch():
    x = rec(w=np.float64([0.0]))
    ups = [rec(w=np.float64([1.0])), rec(w=np.float64([3.0]))]
    avg, tau = aggregate_updates(x, ups, [1, 1], [1, 3], "fedavg")
    assert float(avg["w"].numpy()[0]) == 2.0 and tau == 2.0
    nova, _ = aggregate_updates(x, ups, [1, 1], [1, 3], "fednova")
    assert float(nova["w"].numpy()[0]) == pytest.approx(2.0)  # 2 * (1/2*1 + 1/2*1)
    with pytest.raises(ValueError, match="aggregation"):
        aggregate_updates(x, ups, [1, 1], [1, 1], "median")


def test_normalisers():
    assert fednova_normaliser(10) == 10.0
    assert fednova_normaliser(0, momentum=0.9) == 0.0
    assert fednova_normaliser(1, momentum=0.9) == pytest.approx(1.0)
    # tau = 2: sum over steps of (1 - rho^(tau - k)) / (1 - rho) = (1 + rho) + 1
    assert fednova_normaliser(2, momentum=0.5) == pytest.approx(2.5)
    rho10 = 0.9
    assert fednova_normaliser(10, momentum=rho10) == pytest.approx(
        sum((1 - rho10 ** (10 - k)) / (1 - rho10) for k in range(10)))
    rho, tau = 0.9, 5
    assert fednova_normaliser(tau, momentum=rho) == pytest.approx((tau - rho * (1 - rho**tau) / (1 - rho)) / (1 - rho))
    alpha = 0.1
    assert fednova_normaliser(tau, proximal_mu_lr=alpha) == pytest.approx((1 - (1 - alpha) ** tau) / alpha)


def test_check_update():
    ref = rec(w=np.zeros((2, 2), np.float32), n=np.int64(0))
    assert check_update(ref, rec(w=np.ones((2, 2), np.float32), n=np.int64(3))) is None
    assert "shape" in check_update(ref, rec(w=np.ones((2, 3), np.float32), n=np.int64(3)))
    assert "dtype" in check_update(ref, rec(w=np.ones((2, 2), np.float64), n=np.int64(3)))
    assert "keys" in check_update(ref, rec(w=np.ones((2, 2), np.float32)))
    assert "NaN" in check_update(ref, rec(w=np.full((2, 2), np.nan, np.float32), n=np.int64(3)))
    assert "NaN" in check_update(ref, rec(w=np.full((2, 2), np.inf, np.float32), n=np.int64(3)))


# The laptop profile at beta = 0.8: two robots with ~320 images (40 batches x 3 epochs = 120 steps),
# five with ~32 (12 steps); p = 0.4, 0.4 and 0.04 x 5.
SKEWED_WEIGHTS = [320, 320, 32, 32, 32, 32, 32]
SKEWED_STEPS = [120, 120, 12, 12, 12, 12, 12]


def test_fednova_extrapolation_by_hand():
    # tau_eff = 0.8 * 120 + 0.2 * 12 = 98.4; sum p / a = 0.8 / 120 + 0.2 / 12 = 0.02333...
    assert fednova_extrapolation(SKEWED_WEIGHTS, SKEWED_STEPS) == pytest.approx(98.4 * (0.8 / 120 + 0.2 / 12))
    assert fednova_extrapolation([1, 2, 3], [7, 7, 7]) == pytest.approx(1.0)  # equal steps: FedAvg
    # a client without steps moves nothing but keeps its share in tau_eff: p = 1/2, tau_eff = 2, S = 2 / 8
    assert fednova_extrapolation([1, 1], [4, 0]) == pytest.approx(0.25)
    # with local momentum 0.9 the normalisers spread further apart, and so does S
    momentum = [fednova_normaliser(t, momentum=0.9) for t in SKEWED_STEPS]
    assert fednova_extrapolation(SKEWED_WEIGHTS, momentum) == pytest.approx(3.893, abs=1e-3)


def test_fednova_diverges_where_local_training_saturates_and_fedavg_does_not():
    """Why vanilla FedNova collapsed under quantity skew (docs/experiments.md).

    Every robot minimises (x - c)^2 / 2 by gradient descent with lr 0.5 for its own number of
    steps, which brings each of them to c (the saturated regime: x_i - c = 0.5^tau_i (x - c)).
    FedNova's aggregate then lands at x + S (c - x): the error is multiplied by 1 - S = -1.30 each
    round and grows, while FedAvg's lands on c. Nothing here is a bug in the rule; it is FedNova's
    arithmetic meeting uneven step counts and local updates far from linear.
    """
    c, lr = 1.0, 0.5
    extrapolation = fednova_extrapolation(SKEWED_WEIGHTS, SKEWED_STEPS)
    nova = avg = 0.0
    for _ in range(10):
        nova_locals = [rec(w=np.float64([c + (1 - lr) ** t * (nova - c)])) for t in SKEWED_STEPS]
        avg_locals = [rec(w=np.float64([c + (1 - lr) ** t * (avg - c)])) for t in SKEWED_STEPS]
        out, _ = fednova_aggregate(rec(w=np.float64([nova])), nova_locals, SKEWED_WEIGHTS, SKEWED_STEPS)
        nova = float(out["w"].numpy()[0])
        avg = float(weighted_average(avg_locals, SKEWED_WEIGHTS)["w"].numpy()[0])
    # (the small robots keep 0.5^12 of their error, hence not exactly |1 - S|^10)
    assert abs(nova - c) == pytest.approx(abs(1 - extrapolation) ** 10 * abs(0.0 - c), rel=1e-2)
    assert abs(nova - c) > 10 * abs(0.0 - c)  # ten rounds: 13x further from c than the start
    assert avg == pytest.approx(c, abs=1e-3)


def test_bounded_step_by_hand():
    # S = 2.296 > 1.5: tau_eff = 1.5 / (0.8 / 120 + 0.2 / 12) = 64.29 instead of 98.4
    inverse = 0.8 / 120 + 0.2 / 12
    assert effective_steps(SKEWED_WEIGHTS, SKEWED_STEPS) == pytest.approx(98.4)
    assert effective_steps(SKEWED_WEIGHTS, SKEWED_STEPS, max_extrapolation=1.5) == pytest.approx(1.5 / inverse)
    assert effective_steps(SKEWED_WEIGHTS, SKEWED_STEPS, max_extrapolation=3.0) == pytest.approx(98.4)  # S < 3
    assert effective_steps(SKEWED_WEIGHTS, SKEWED_STEPS, max_extrapolation=1.0) == pytest.approx(1 / inverse)
    assert effective_steps([1, 1], [0, 0], max_extrapolation=1.5) == 0.0  # nobody moved: nothing to bound
    for bad in (0.5, 0, float("inf"), float("nan"), True, "1.5"):
        with pytest.raises(ValueError, match="max_extrapolation"):
            effective_steps(SKEWED_WEIGHTS, SKEWED_STEPS, max_extrapolation=bad)


def test_bounded_fednova_keeps_the_direction_and_scales_the_step():
    x = rec(w=np.float64([0.0, 0.0]))
    models = [rec(w=np.float64([4.0, 0.0])), rec(w=np.float64([0.0, 1.0]))]
    weights, steps = [3, 1], [4, 1]
    # p = (3/4, 1/4); direction sum p (x_i - x) / a_i = (3/4, 1/4); tau_eff = 13/4; S = 13/4 * 7/16 = 91/64
    paper, tau = fednova_aggregate(x, models, weights, steps)
    assert tau == pytest.approx(13 / 4)
    np.testing.assert_allclose(paper["w"].numpy(), [13 / 4 * 3 / 4, 13 / 4 * 1 / 4])
    bounded, tau = fednova_aggregate(x, models, weights, steps, max_extrapolation=1.2)
    assert tau == pytest.approx(1.2 / (7 / 16))
    np.testing.assert_allclose(bounded["w"].numpy(), [1.2 / (7 / 16) * 3 / 4, 1.2 / (7 / 16) * 1 / 4])
    # the weights on the updates x_i - x now sum to 1.2: c_i = p_i tau / a_i
    assert (0.75 / 4 + 0.25 / 1) * tau == pytest.approx(1.2)
    same, _ = fednova_aggregate(x, models, weights, steps, max_extrapolation=1.5)  # S = 1.42 < 1.5
    np.testing.assert_array_equal(same["w"].numpy(), paper["w"].numpy())
    # aggregate_updates takes the same bound, and ignores it for FedAvg (whose weights sum to 1)
    via, tau_via = aggregate_updates(x, models, weights, steps, "fednova", max_extrapolation=1.2)
    np.testing.assert_array_equal(via["w"].numpy(), bounded["w"].numpy())
    assert tau_via == tau
    avg, _ = aggregate_updates(x, models, weights, steps, "fedavg", max_extrapolation=1.2)
    np.testing.assert_array_equal(avg["w"].numpy(), weighted_average(models, weights)["w"].numpy())
    robust, _ = aggregate_updates(x, models, weights, steps, "fednova", robust="clip", clip_norm=100.0,
                                  max_extrapolation=1.2)
    np.testing.assert_allclose(robust["w"].numpy(), bounded["w"].numpy())


def test_bounded_fednova_converges_where_the_papers_step_diverges():
    """The saturated federation of the test above: with S bounded at 1.5 each round multiplies the error by 0.5."""
    c, lr = 1.0, 0.5
    nova = 0.0
    for _ in range(10):
        nova_locals = [rec(w=np.float64([c + (1 - lr) ** t * (nova - c)])) for t in SKEWED_STEPS]
        out, _ = fednova_aggregate(rec(w=np.float64([nova])), nova_locals, SKEWED_WEIGHTS, SKEWED_STEPS,
                                   max_extrapolation=1.5)
        nova = float(out["w"].numpy()[0])
    assert abs(nova - c) == pytest.approx(0.5 ** 10, rel=1e-2)
