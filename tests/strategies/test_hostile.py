"""Robots that lie (:mod:`tests.strategies.hostile_app`): none of it changes more than a recorded rejection.

Every lie is compared with a baseline run that differs only where the lie is refused: a query lie
with the same federation without the liar (the liar must be left out of the ranking, and the
honest robots keep their tiers, groups and scores), a training-reply lie with the same federation
in which the liar fails that message honestly (it must be that round's only failure, named with
its reason, and the global model bit-identical). Each run must finish all its rounds.
"""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import Array, ArrayRecord, ConfigRecord, MetricRecord
from flwr.serverapp.strategy import FedAvg

from strategies.claims import ReplyLimits
from strategies.local_grid import LocalGrid
from strategies.mtf_grasp import MTFGrasp
from strategies.nodes import evaluate_robots
from strategies.protocol import EPOCHS
from strategies.screened import ScreenedFedAvg, ScreenedFedNova, ScreenedRounds
from tests.strategies import hostile_app, toy_app

N = 7
ROUNDS = 2
LOW_LIAR, TOP_LIAR = 4, 0  # robot 4 is low-level in the honest ranking, robot 0 top-level
# The toy robots hold three classes and train by plain SGD: the checks are exact.
LIMITS = ReplyLimits(num_classes=hostile_app.NUM_CLASSES, momentum=0.0)


def nodes(liar: int | None = None, absent: int | None = None, **misbehaviour: object) -> dict[int, dict[str, object]]:
    """The toy federation; ``liar`` gets ``misbehaviour`` in its node config, ``absent`` is left out."""
    configs = toy_app.node_configs(N, {liar: misbehaviour} if liar is not None else None)
    if absent is not None:
        del configs[toy_app.node_id(absent)]
    return configs


def run(configs: dict[int, dict[str, object]], relay: str = "client", aggregation: str = "fednova",
        **options: object) -> tuple[MTFGrasp, ArrayRecord]:
    strategy = MTFGrasp(num_top=2, top_epochs=2, low_epochs=3, min_nodes=N - 1, relay=relay,
                        aggregation=aggregation, limits=LIMITS, **options)
    grid = LocalGrid(hostile_app.make_app(relay == "client"), configs)
    result = strategy.start(grid, toy_app.initial_arrays(), num_rounds=ROUNDS, timeout=30)
    assert len(strategy.history) == ROUNDS  # the run finished
    strategy.last_result = result
    return strategy, result.arrays


def assert_same_model(a: ArrayRecord, b: ArrayRecord) -> None:
    assert list(a) == list(b)
    for key in a:
        assert np.array_equal(a[key].numpy(), b[key].numpy()), key


# ---------------------------------------------------------------------------- query lies
@pytest.mark.parametrize("kind", list(hostile_app.QUERY_LIES))
def test_query_lie_leaves_the_liar_out_and_the_honest_ranking_as_it_was(kind):
    # Prepare
    honest, honest_model = run(nodes(absent=LOW_LIAR))

    # Execute
    strategy, model = run(nodes(LOW_LIAR, lie=kind, **{"lie-on": "query"}))

    # Assert: left out with a reason naming the number; the honest robots exactly as without it
    assert list(strategy.excluded) == [str(LOW_LIAR)]
    reason = strategy.excluded[str(LOW_LIAR)]
    assert reason.startswith(f"robot {LOW_LIAR} (node {toy_app.node_id(LOW_LIAR)}) refused from the ranking: ")
    assert "'dds'" in reason or "'num-examples'" in reason
    assert strategy.ranking.to_rows() == honest.ranking.to_rows()
    assert [r.key for r in strategy.ranking.top_level] == ["1", "0"]
    assert all(not o.failures for o in strategy.history)
    assert_same_model(model, honest_model)


def test_the_paper_ranking_lie_would_have_made_the_liar_top_level():
    # Prepare: a ranking lie (dds 1e9, 10^12 samples), with no bounds on what is claimed
    lie = nodes(LOW_LIAR, lie="both-huge", **{"lie-on": "query"})
    lax = ReplyLimits(max_num_examples=10**13, num_classes=10**9)
    strategy = MTFGrasp(num_top=2, min_nodes=N - 1, limits=lax)

    # Execute
    strategy.rank(LocalGrid(hostile_app.make_app(True), lie), timeout=5)

    # Assert: this is what the bounds prevent (the test above fails without them)
    assert strategy.ranking.top_level[0].key == str(LOW_LIAR)


# ---------------------------------------------------------------------------- training-reply lies
POSITIONS = [  # (message type lied on, liar, relay)
    ("train", LOW_LIAR, "client"),
    ("train", LOW_LIAR, "server"),
    ("train.top", TOP_LIAR, "client"),
    ("train", TOP_LIAR, "server"),  # relay="server": a top-level robot's both replies are plain train
    ("train.group", TOP_LIAR, "client"),
    ("train.aggregate", TOP_LIAR, "client"),
]
TRAIN_CASES = [(message_type, liar, relay, kind) for message_type, liar, relay in POSITIONS
               for kind in hostile_app.lie_kinds(message_type)]


@pytest.mark.slow
@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
@pytest.mark.parametrize("message_type, liar, relay, kind", TRAIN_CASES)
def test_training_reply_lie_is_that_rounds_failure_and_nothing_else(message_type, liar, relay, kind, aggregation):
    # Prepare: the same federation in which the liar fails that message honestly
    honest, honest_model = run(nodes(liar, **{"fail-on": message_type}), relay, aggregation)

    # Execute
    strategy, model = run(nodes(liar, lie=kind, **{"lie-on": message_type}), relay, aggregation)

    # Assert: the liar is each round's only failure, refused by a check (not an error of the app)
    for outcome, baseline in zip(strategy.history, honest.history, strict=True):
        assert list(outcome.failures) == [str(liar)] == list(baseline.failures)
        assert "error reply" not in outcome.failures[str(liar)]
        assert outcome.num_updates == baseline.num_updates
        assert outcome.model_refused is None
    assert strategy.ranking.to_rows() == honest.ranking.to_rows()
    assert_same_model(model, honest_model)


def test_normaliser_inf_under_mtf_nova_names_the_liar_and_keeps_the_model_finite():
    # Prepare / Execute: a low-level robot's normaliser = inf under MTF-Grasp-Nova
    strategy, model = run(nodes(LOW_LIAR, lie="normaliser-inf", **{"lie-on": "train"}), "client", "fednova")

    # Assert
    first = strategy.history[0]
    assert first.failures == {str(LOW_LIAR): "'normaliser' must be a finite number, got inf"}
    assert all(np.isfinite(model[k].numpy()).all() for k in model)


@pytest.mark.parametrize("kind, expected", [
    ("npy-header-1e13", "array 'w' declares shape (10000000000000,) and dtype float32 in its .npy header, "
                        "expected (3,) and float32"),
    ("metadata-shape-1e13", "array 'w' has shape (10000000000000,), expected (3,)"),
    ("stype-unknown", "array 'w' has stype 'torch.save', expected 'numpy.ndarray'"),
    ("bytes-extra", "array 'w' is 148 bytes, expected 140"),
    ("weights-1e30", "array 'w' holds values up to 1e+30, beyond the bound 1e+06"),
    ("num-examples-inflated", "'num-examples' = 10000 differs from its ranking report, 10"),
    ("num-steps-1e9", "'num-steps' = 1000000000 is above 3 epochs x 10 samples = 30"),
    ("normaliser-doubled", "'normaliser' = 6.0 but 3 steps with momentum 0.0 give 3.0"),
])
def test_rejections_say_what_is_wrong(kind, expected):
    # Execute
    strategy, _ = run(nodes(LOW_LIAR, lie=kind, **{"lie-on": "train"}))

    # Assert
    assert strategy.history[0].failures[str(LOW_LIAR)].startswith(expected)


# ---------------------------------------------------------------------------- evaluation lies
@pytest.mark.parametrize("kind", list(hostile_app.EVALUATION_LIES))
def test_evaluation_lie_is_left_out_of_the_federated_mean(kind):
    # Prepare: every robot evaluates; the baseline's liar fails its evaluation honestly
    honest, _ = run(nodes(LOW_LIAR, **{"fail-on": "evaluate"}), fraction_evaluate=1.0)

    # Execute
    strategy, _ = run(nodes(LOW_LIAR, lie=kind, **{"lie-on": "evaluate"}), fraction_evaluate=1.0)

    # Assert: the same federated figures as without the liar's evaluation, all finite
    for server_round in range(1, ROUNDS + 1):
        metrics = strategy_metrics(strategy, server_round)
        assert metrics == strategy_metrics(honest, server_round)
        assert all(np.isfinite(v) for v in metrics.values())


def strategy_metrics(strategy: MTFGrasp, server_round: int) -> dict[str, float]:
    return dict(strategy.last_result.evaluate_metrics_clientapp[server_round])


@pytest.mark.parametrize("kind, reason", [
    ("num-examples-inf", "evaluation refused: 'num-examples' must be a finite number, got inf"),
    ("num-examples-1e12", "evaluation refused: 'num-examples' = 1000000000000 is above the bound"),
])
def test_evaluate_robots_names_an_implausible_count(kind, reason):
    # Prepare
    configs = nodes(LOW_LIAR, lie=kind, **{"lie-on": "evaluate"})
    keys = {node: str(config["partition-id"]) for node, config in configs.items()}

    # Execute
    results = evaluate_robots(LocalGrid(hostile_app.make_app(False), configs), keys, timeout=5,
                              arrays=toy_app.initial_arrays())

    # Assert: the liar's count is refused, a robot's own NaN figures would pass as reported
    assert str(results[str(LOW_LIAR)]).startswith(reason)
    assert all(isinstance(results[k], MetricRecord) for k in keys.values() if k != str(LOW_LIAR))


# ---------------------------------------------------------------------------- vanilla strategies
VANILLA_KINDS = ["num-examples-inflated", "num-steps-1e9", "normaliser-inf", "normaliser-doubled", "weights-nan",
                 "weights-1e30", "npy-header-1e13", "stype-unknown"]


def run_vanilla(strategy_class: type, configs: dict[int, dict[str, object]]) -> tuple[ScreenedRounds, ArrayRecord]:
    keys = {node: str(config["partition-id"]) for node, config in configs.items()}
    reported = {node: sum(toy_app.ROBOTS[int(config["partition-id"])][0]) for node, config in configs.items()}
    strategy = strategy_class(robot_keys=keys, reported=reported, limits=LIMITS, fraction_evaluate=0.0,
                              min_available_nodes=1, min_train_nodes=1)
    result = strategy.start(LocalGrid(hostile_app.make_app(False), configs), toy_app.initial_arrays(),
                            num_rounds=1, timeout=30, train_config=ConfigRecord({EPOCHS: 2}))
    return strategy, result.arrays


@pytest.mark.parametrize("strategy_class", [ScreenedFedAvg, ScreenedFedNova])
@pytest.mark.parametrize("kind", VANILLA_KINDS)
def test_vanilla_strategies_refuse_the_same_lies(strategy_class, kind):
    # Prepare
    honest, honest_model = run_vanilla(strategy_class, nodes(LOW_LIAR, **{"fail-on": "train"}))

    # Execute
    strategy, model = run_vanilla(strategy_class, nodes(LOW_LIAR, lie=kind, **{"lie-on": "train"}))

    # Assert
    assert list(strategy.last_failures) == [str(LOW_LIAR)] == list(honest.last_failures)
    assert "error reply" not in strategy.last_failures[str(LOW_LIAR)]
    assert_same_model(model, honest_model)


# ---------------------------------------------------------------------------- the new global model
class NaNGroups(MTFGrasp):
    """A strategy whose outer aggregation goes wrong (the last line of defence is what is tested)."""

    def aggregate_groups(self, server_round, results):
        arrays, metrics = super().aggregate_groups(server_round, results)
        if server_round == 2:
            arrays = ArrayRecord({k: Array(np.full_like(v.numpy(), np.nan)) for k, v in arrays.items()})
        return arrays, metrics


def test_a_non_finite_global_model_is_refused_and_the_previous_one_kept():
    # Prepare
    strategy = NaNGroups(num_top=2, min_nodes=N, max_round_retries=1)
    first = MTFGrasp(num_top=2, min_nodes=N)
    first_model = first.start(LocalGrid(toy_app.make_app(True), toy_app.node_configs()), toy_app.initial_arrays(),
                              num_rounds=1, timeout=30).arrays

    # Execute
    result = strategy.start(LocalGrid(toy_app.make_app(True), toy_app.node_configs()), toy_app.initial_arrays(),
                            num_rounds=2, timeout=30)

    # Assert: round 2 was tried twice, recorded as refused, and round 1's model stands
    second = strategy.history[1]
    assert second.attempts == 2
    assert second.model_refused == "array 'w' holds NaN or Inf"
    assert second.to_dict()["model-refused"] == "array 'w' holds NaN or Inf"
    assert second.failed_attempts[0]["model-refused"] == "array 'w' holds NaN or Inf"
    assert "model-refused" not in strategy.history[0].to_dict()
    assert_same_model(result.arrays, first_model)


class NaNFedAvg(FedAvg):
    def aggregate_train(self, server_round, replies):
        arrays, metrics = super().aggregate_train(server_round, replies)
        return ArrayRecord({k: Array(np.full_like(v.numpy(), np.nan)) for k, v in arrays.items()}), metrics


class ScreenedNaNFedAvg(ScreenedRounds, NaNFedAvg):
    pass


def test_vanilla_strategy_keeps_the_previous_model_when_the_new_one_is_not_finite():
    # Execute
    strategy, model = run_vanilla(ScreenedNaNFedAvg, nodes())

    # Assert
    assert strategy.last_model_refused == "array 'w' holds NaN or Inf"
    assert_same_model(model, toy_app.initial_arrays())


# ---------------------------------------------------------------------------- honest runs
@pytest.mark.parametrize("relay", ["client", "server"])
def test_exact_limits_refuse_no_honest_robot_and_change_no_number(relay):
    # Prepare
    configs = toy_app.node_configs()
    default = MTFGrasp(num_top=2, aggregation="fednova", relay=relay, min_nodes=N)
    exact = MTFGrasp(num_top=2, aggregation="fednova", relay=relay, min_nodes=N, limits=LIMITS)

    # Execute
    a = default.start(LocalGrid(toy_app.make_app(relay == "client"), configs), toy_app.initial_arrays(),
                      num_rounds=2, timeout=30)
    b = exact.start(LocalGrid(toy_app.make_app(relay == "client"), configs), toy_app.initial_arrays(),
                    num_rounds=2, timeout=30)

    # Assert
    assert not exact.excluded and all(not o.failures for o in exact.history)
    assert_same_model(a.arrays, b.arrays)


def test_hostile_case_count():
    # the figures docs/strategies.md and docs/reliability.md quote
    query_cases = len(hostile_app.QUERY_LIES)
    train_cases = 2 * len(TRAIN_CASES)  # FedAvg and FedNova at both tiers
    evaluation_cases = len(hostile_app.EVALUATION_LIES)
    vanilla_cases = 2 * len(VANILLA_KINDS)
    assert (query_cases, train_cases, evaluation_cases, vanilla_cases) == (15, 260, 6, 16)
