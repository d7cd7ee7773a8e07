"""Vanilla FedAvg / FedNova with screened, bounded rounds, configured in the constructor."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import Array, ConfigRecord

from strategies.errors import NotEnoughUpdates
from strategies.local_grid import LocalGrid
from strategies.protocol import EPOCHS
from strategies.screened import ScreenedFedAvg, ScreenedFedNova
from tests.strategies import toy_app

N = 7
KEYS = {toy_app.node_id(p): str(p) for p in range(N)}
VANILLA = dict(fraction_evaluate=0.0, min_available_nodes=1, min_train_nodes=1)


def run(strategy, grid, rounds=1):
    return strategy.start(grid, toy_app.initial_arrays(), num_rounds=rounds, timeout=7,
                          train_config=ConfigRecord({EPOCHS: 1}))


@pytest.mark.parametrize("strategy_class", [ScreenedFedAvg, ScreenedFedNova])
def test_failures_are_recorded_and_the_rest_aggregated(strategy_class):
    # Prepare: robot 3 fails, robot 5 replies NaN, robot 6 is gone
    grid = LocalGrid(toy_app.make_app(relay=False),
                     toy_app.node_configs(N, {3: {"fail-on": "always"}, 5: {"poison": True}}))
    grid.offline.add(toy_app.node_id(6))
    strategy = strategy_class(robot_keys=KEYS, min_updates=1, **VANILLA)

    # Execute
    result = run(strategy, grid)

    # Assert
    assert list(strategy.last_failures) == ["3", "5", "6"]
    assert "configured to fail" in strategy.last_failures["3"]
    assert strategy.last_failures["5"] == "array 'w' holds NaN or Inf"
    assert strategy.last_failures["6"] == "not connected"
    assert strategy.last_updates == N - 3
    assert np.isfinite(result.arrays["w"].numpy()).all()


@pytest.mark.parametrize("strategy_class", [ScreenedFedAvg, ScreenedFedNova])
def test_an_integer_array_keeps_its_dtype_round_after_round(strategy_class):
    # Prepare: a model with an int64 step counter, like BatchNorm's num_batches_tracked
    initial = toy_app.initial_arrays()
    initial["n"] = Array(np.array(0, dtype=np.int64))
    grid = LocalGrid(toy_app.make_app(relay=False), toy_app.node_configs(N))
    strategy = strategy_class(robot_keys=KEYS, **VANILLA)

    # Execute: two rounds (Flower's own FedAvg returns the counter as float64 after round 1, and
    # round 2's int64 replies would then be refused for their dtype)
    result = strategy.start(grid, initial, num_rounds=2, timeout=7, train_config=ConfigRecord({EPOCHS: 1}))

    # Assert: every robot counted in round 2; the counter is the rounded sample-weighted mean of the
    # robots' steps, twice (FedNova's paper step moves it by tau_eff, the same mean)
    assert strategy.last_failures == {} and strategy.last_updates == N
    robots = [toy_app.ROBOTS[p] for p in range(N)]
    mean_steps = sum(sum(counts) * steps for counts, steps in robots) / sum(sum(counts) for counts, _ in robots)
    counter = result.arrays["n"].numpy()
    assert counter.dtype == np.int64 and counter.shape == ()
    assert int(counter) == round(round(mean_steps) + mean_steps)


def test_too_few_updates_stop_with_the_resumed_round_number():
    # Prepare: a resumed run whose Flower round 1 is the run's round 4
    everyone_fails = {p: {"fail-on": "always"} for p in range(N)}
    grid = LocalGrid(toy_app.make_app(relay=False), toy_app.node_configs(N, everyone_fails))
    strategy = ScreenedFedAvg(robot_keys=KEYS, min_updates=2, round_offset=3, **VANILLA)

    # Execute / Assert
    with pytest.raises(NotEnoughUpdates, match=r"round 4: 0 usable updates, fewer than min-updates=2"):
        run(strategy, grid)


def test_silent_robot_is_named_with_the_reply_timeout_of_start():
    # Prepare: robot 2 is connected but never answers
    class SilentGrid(LocalGrid):
        def pull_messages(self, message_ids):
            return [r for r in super().pull_messages(message_ids)
                    if r.metadata.src_node_id != toy_app.node_id(2)]

    grid = SilentGrid(toy_app.make_app(relay=False), toy_app.node_configs(N))
    strategy = ScreenedFedAvg(robot_keys=KEYS, **VANILLA)

    # Execute
    run(strategy, grid)

    # Assert
    assert strategy.last_failures == {"2": "no reply within 7s"}
