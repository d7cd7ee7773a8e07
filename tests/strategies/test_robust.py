"""Robust aggregation (``robust=``): by hand on small arrays, then one poisoning robot in the toy federation.

The poisoner (``poison-scale`` of :mod:`tests.strategies.hostile_app`) sends a sign-flipped update
1000 times as large as its honest one: finite, the right shape, plausible numbers, so every check
of :mod:`strategies.claims` lets it through. Plain FedAvg/FedNova is pulled far off; each robust
rule keeps the global model close to the honest federation's.
"""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord

from strategies.aggregation import aggregate_updates, robust_combine
from strategies.local_grid import LocalGrid
from strategies.mtf_grasp import MTFGrasp
from strategies.relay import robust_rule
from tests.strategies import hostile_app, toy_app

N = 7
POISONER = 4  # low-level, in a group of four (robots 0, 2, 4, 6)
POISON = {"poison-scale": -1000.0}
RULES = ["clip", "median", "trimmed-mean"]


def rec(**arrays: np.ndarray) -> ArrayRecord:
    return ArrayRecord({k: Array(np.asarray(v)) for k, v in arrays.items()})


# ---------------------------------------------------------------------------- the rules by hand
def test_median_and_trimmed_mean_by_hand():
    # Prepare: five clients, one far off in the second coordinate
    updates = [{"w": np.array([1.0, 2.0])}, {"w": np.array([2.0, 3.0])}, {"w": np.array([3.0, 4.0])},
               {"w": np.array([4.0, 5.0])}, {"w": np.array([5.0, 1e9])}]
    p = [0.2] * 5

    # Execute
    median = robust_combine(updates, p, "median", {"w"})
    trimmed = robust_combine(updates, p, "trimmed-mean", {"w"}, trim_fraction=0.2)  # k = ceil(0.2 * 5) = 1

    # Assert
    np.testing.assert_array_equal(median["w"], [3.0, 4.0])
    np.testing.assert_array_equal(trimmed["w"], [3.0, 4.0])  # mean of (2, 3, 4) and of (3, 4, 5)


def test_trimmed_mean_keeps_at_least_the_median_of_three():
    updates = [{"w": np.array([1.0])}, {"w": np.array([2.0])}, {"w": np.array([1e9])}]
    assert robust_combine(updates, [1 / 3] * 3, "trimmed-mean", {"w"}, trim_fraction=0.1)["w"][0] == 2.0


def test_clip_bounds_each_update_by_the_median_norm_then_takes_the_weighted_mean():
    # Prepare: norms 1, 2 and 100; the median norm is 2
    updates = [{"w": np.array([1.0, 0.0])}, {"w": np.array([0.0, 2.0])}, {"w": np.array([60.0, 80.0])}]
    p = [0.5, 0.25, 0.25]

    # Execute
    adaptive = robust_combine(updates, p, "clip", {"w"})
    fixed = robust_combine(updates, p, "clip", {"w"}, clip_norm=1.0)

    # Assert
    # the third update scaled to norm 2 is (1.2, 1.6); the second to norm 1 is (0, 1), the third (0.6, 0.8)
    np.testing.assert_allclose(adaptive["w"], [0.5 * 1 + 0.25 * 1.2, 0.25 * 2 + 0.25 * 1.6])
    np.testing.assert_allclose(fixed["w"], [0.5 * 1 + 0.25 * 0.6, 0.25 * 1 + 0.25 * 0.8])


def test_integer_arrays_take_the_median_and_stay_out_of_the_norms():
    # Prepare: a counter that one client inflates enormously, next to float weights
    reference = rec(w=np.zeros(2, np.float32), n=np.int64(10))
    models = [rec(w=np.ones(2, np.float32), n=np.int64(15)), rec(w=np.ones(2, np.float32), n=np.int64(16)),
              rec(w=np.ones(2, np.float32), n=np.int64(10**15))]

    # Execute
    model, _ = aggregate_updates(reference, models, [1, 1, 1], [1, 1, 1], "fedavg", robust="clip")

    # Assert: the float update is not clipped because of the counter
    np.testing.assert_array_equal(model["w"].numpy(), [1.0, 1.0])
    assert model["n"].numpy().shape == () and int(model["n"].numpy()) == 16


@pytest.mark.parametrize("robust", [None, *RULES])
def test_zero_dimensional_arrays_keep_their_shape(robust):
    # a BatchNorm num_batches_tracked is a 0-d tensor: a 1-d aggregate would fail the next round's shape check
    reference = rec(w=np.zeros(2, np.float32), n=np.int64(10))
    models = [rec(w=np.ones(2, np.float32), n=np.int64(12)) for _ in range(3)]
    model, _ = aggregate_updates(reference, models, [1, 1, 1], [1, 1, 1], "fednova", robust=robust)
    assert model["n"].numpy().shape == () and model["n"].shape == ()


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
def test_clip_that_clips_nothing_is_the_plain_rule(aggregation):
    # Prepare
    reference = rec(w=np.zeros(3, np.float32))
    models = [rec(w=np.full(3, v, np.float32)) for v in (0.5, 1.0, 2.0)]
    weights, normalisers = [10, 20, 30], [2.0, 3.0, 5.0]

    # Execute
    plain, tau = aggregate_updates(reference, models, weights, normalisers, aggregation)
    clipped, tau_clipped = aggregate_updates(reference, models, weights, normalisers, aggregation, robust="clip",
                                             clip_norm=1e9)

    # Assert
    np.testing.assert_allclose(clipped["w"].numpy(), plain["w"].numpy(), rtol=1e-6)
    assert tau_clipped == tau


# ---------------------------------------------------------------------------- one poisoning robot
def global_w(robust: str | None, relay: str = "client", aggregation: str = "fedavg", poisoner: int | None = POISONER,
             **options: object) -> float:
    """The first entry of ``w`` after one round of the toy federation with ``poisoner`` poisoning."""
    configs = toy_app.node_configs(N, {poisoner: POISON} if poisoner is not None else None)
    options = {"num_top": 2, "top_epochs": 5, "low_epochs": 15, **options}
    strategy = MTFGrasp(min_nodes=N, relay=relay, aggregation=aggregation, robust=robust, **options)
    result = strategy.start(LocalGrid(hostile_app.make_app(relay == "client"), configs), toy_app.initial_arrays(),
                            num_rounds=1, timeout=30)
    return float(result.arrays["w"].numpy()[0])


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
@pytest.mark.parametrize("relay", ["client", "server"])
@pytest.mark.parametrize("rule", RULES)
def test_one_poisoning_low_level_robot_cannot_move_the_robust_global_model_far(rule, relay, aggregation):
    # Prepare: the honest federation's model, a step of about 1.3 from the initial 0
    honest = global_w(None, relay, aggregation, poisoner=None)

    # Execute
    plain = global_w(None, relay, aggregation)
    robust = global_w(rule, relay, aggregation)

    # Assert: the poisoner drags plain aggregation by more than ten honest steps (the test can
    # fail), and the robust rule stays within 40% of one honest step of the honest model
    assert abs(plain - honest) > 10 * abs(honest)
    assert abs(robust - honest) < 0.4 * abs(honest)


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
@pytest.mark.parametrize("rule", RULES)
def test_the_outer_tier_is_robust_too(rule, aggregation):
    # Prepare: every robot its own group (num_top = N, no top epochs): the poisoner is one of seven
    # group models at the server, relayed by nobody
    flat = {"num_top": N, "top_epochs": 0}
    honest = global_w(None, "server", aggregation, poisoner=None, **flat)

    # Execute
    plain = global_w(None, "server", aggregation, **flat)
    robust = global_w(rule, "server", aggregation, **flat)

    # Assert
    assert abs(plain - honest) > 10 * abs(honest)
    assert abs(robust - honest) < 0.4 * abs(honest)


def test_a_poisoning_top_level_robot_with_two_groups_needs_a_fixed_clip_norm():
    # Prepare: robot 0 seeds its group with the poison; with two groups neither the median of two
    # group models nor the median of two norms can outvote it (documented in docs/strategies.md)
    honest = global_w(None, "server", poisoner=None)

    # Execute
    median = global_w("median", "server", poisoner=0)
    clipped = global_w("clip", "server", poisoner=0, clip_norm=2.0)

    # Assert
    assert abs(median - honest) > 10 * abs(honest)
    assert abs(clipped - honest) < abs(honest)


@pytest.mark.parametrize("rule", RULES)
def test_the_relay_aggregates_its_group_by_the_strategys_rule(rule):
    # Prepare
    grid = LocalGrid(hostile_app.make_app(True), toy_app.node_configs(N, {POISONER: POISON}))
    strategy = MTFGrasp(num_top=2, min_nodes=N, robust=rule, clip_norm=1.5 if rule == "clip" else None)

    # Execute
    relayed = strategy.start(grid, toy_app.initial_arrays(), num_rounds=1, timeout=30).arrays

    # Assert: the train.aggregate messages named the rule, and the relays' group models are the
    # server's own robust aggregation of the same updates
    aggregates = [m for m in grid.delivered if m.metadata.message_type == "train.aggregate"]
    assert aggregates and all(robust_rule(m.content)[0] == rule for m in aggregates)
    assert all(not o.failures for o in strategy.history)
    on_server = MTFGrasp(num_top=2, min_nodes=N, robust=rule, relay="server", clip_norm=1.5 if rule == "clip" else None)
    served = on_server.start(LocalGrid(hostile_app.make_app(False), toy_app.node_configs(N, {POISONER: POISON})),
                             toy_app.initial_arrays(), num_rounds=1, timeout=30).arrays
    for key in relayed:
        np.testing.assert_array_equal(relayed[key].numpy(), served[key].numpy())


def test_plain_runs_send_the_relay_no_robust_key():
    grid = LocalGrid(toy_app.make_app(True), toy_app.node_configs())
    MTFGrasp(num_top=2, min_nodes=N).start(grid, toy_app.initial_arrays(), num_rounds=1, timeout=30)
    aggregates = [m for m in grid.delivered if m.metadata.message_type == "train.aggregate"]
    assert aggregates and all(robust_rule(m.content) == (None, None, 0.2) for m in aggregates)
    assert all("robust" not in m.content["config"] for m in aggregates)


@pytest.mark.parametrize("kwargs, message", [
    ({"robust": "mean"}, r"robust must be one of 'clip', 'trimmed-mean', 'median', got 'mean'"),
    ({"robust": "clip", "clip_norm": 0.0}, r"clip_norm must be > 0, got 0.0"),
    ({"robust": "trimmed-mean", "trim_fraction": 0.5}, r"trim_fraction must be < 0.5, got 0.5"),
])
def test_robust_options_are_checked(kwargs, message):
    with pytest.raises(ValueError, match=r"^MTFGrasp: " + message):
        MTFGrasp(num_top=2, min_nodes=N, **kwargs)
