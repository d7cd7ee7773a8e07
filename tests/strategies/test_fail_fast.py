"""Runs that cannot succeed stop at once and say why (Prepare / Execute / Assert).

Constructor checks, ClientApps without the handlers a message needs, rounds that lost a whole tier,
and waits for robots that will never connect.
"""

from __future__ import annotations

import time

import pytest
from flwr.app import Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from strategies.errors import NotEnoughUpdates, ProtocolError
from strategies.local_grid import LocalGrid
from strategies.mtf_grasp import MTFGrasp
from tests.strategies import toy_app

N = 7


def start(strategy: MTFGrasp, grid: LocalGrid, rounds: int = 1, timeout: float = 30):
    return strategy.start(grid, toy_app.initial_arrays(), num_rounds=rounds, timeout=timeout)


# ---------------------------------------------------------------------------- constructor
@pytest.mark.parametrize("kwargs, error, message", [
    (dict(num_top=8, min_nodes=7), ValueError, r"num_top \(8\) must be at most min_nodes \(7\)"),
    (dict(num_top=0), ValueError, r"num_top must be >= 1, got 0"),
    (dict(num_top=-1), ValueError, r"num_top must be >= 1, got -1"),
    (dict(num_top=2.5), TypeError, r"num_top must be an integer, got 2.5 \(float\)"),
    (dict(num_top="2"), TypeError, r"num_top must be an integer, got '2' \(str\)"),
    (dict(num_top=True), TypeError, r"num_top must be an integer, got True \(bool\)"),
    (dict(min_nodes=0), ValueError, r"min_nodes must be >= 1, got 0"),
    (dict(top_epochs=-1), ValueError, r"top_epochs must be >= 0, got -1"),
    (dict(low_epochs=1.5), TypeError, r"low_epochs must be an integer, got 1.5"),
    (dict(num_inner_rounds=0), ValueError, r"num_inner_rounds must be >= 1, got 0"),
    (dict(min_updates=0), ValueError, r"min_updates must be >= 1, got 0"),
    (dict(max_round_retries=-1), ValueError, r"max_round_retries must be >= 0, got -1"),
    (dict(lambda_dds=-0.5), ValueError, r"lambda_dds must be >= 0.0, got -0.5"),
    (dict(lambda_dds=0, lambda_dqs=0), ValueError, r"lambda_dds and lambda_dqs must not both be 0"),
    (dict(lambda_dqs="high"), TypeError, r"lambda_dqs must be a number, got 'high'"),
    (dict(aggregation="fedprox"), ValueError, r"aggregation must be one of 'fedavg', 'fednova', got 'fedprox'"),
    (dict(relay="peer"), ValueError, r"relay must be one of 'client', 'server', got 'peer'"),
    (dict(grouping="random"), ValueError, r"grouping must be one of 'balanced', 'attribute', got 'random'"),
    (dict(grouping="attribute"), ValueError, r"grouping='attribute' needs group_attribute"),
    (dict(phase_timeout=0), ValueError, r"phase_timeout must be > 0, got 0"),
    (dict(join_patience=-1.0), ValueError, r"join_patience must be > 0, got -1.0"),
    (dict(poll_interval=0.0), ValueError, r"poll_interval must be > 0, got 0.0"),
    (dict(fraction_evaluate=1.5), ValueError, r"fraction_evaluate must be <= 1.0, got 1.5"),
    (dict(fraction_evaluate=float("nan")), ValueError, r"fraction_evaluate must be a number, got NaN"),
    (dict(key_attribute=""), ValueError, r"key_attribute must be a non-empty string"),
    (dict(ranking=[{"key": "0"}]), TypeError, r"ranking must be a strategies.ranking.Ranking"),
    (dict(evaluate_metrics_aggr_fn="mean"), TypeError, r"evaluate_metrics_aggr_fn must be callable"),
])
def test_constructor_names_the_wrong_parameter(kwargs, error, message):
    # Execute / Assert
    with pytest.raises(error, match=r"^MTFGrasp: " + message):
        MTFGrasp(**kwargs)


def test_num_top_equal_to_min_nodes_is_the_one_tier_limit(caplog):
    # Execute
    strategy = MTFGrasp(num_top=N, min_nodes=N)

    # Assert: accepted (every robot its own group), with a warning
    assert strategy.num_top == N
    assert "num_top == min_nodes (7)" in caplog.text


# ---------------------------------------------------------------------------- ClientApps that cannot take part
def without_query() -> ClientApp:
    app = ClientApp()

    @app.train()
    def train(msg: Message, context: Context) -> Message:  # never reached
        raise AssertionError("trained before ranking")

    return app


def test_client_app_without_query_handler_is_one_error_naming_the_handler():
    # Prepare
    grid = LocalGrid(without_query(), toy_app.node_configs(N))
    strategy = MTFGrasp(num_top=2, min_nodes=N)
    started = time.monotonic()

    # Execute
    with pytest.raises(ProtocolError) as caught:
        start(strategy, grid, timeout=600)

    # Assert: at once, one error for all seven nodes, saying what the handler must reply
    assert time.monotonic() - started < 5
    message = str(caught.value)
    assert caught.value.message_type == "query" and len(caught.value.node_ids) == N
    assert "has no @app.query() handler" in message
    assert "'num-examples'" in message and "'dds'" in message and "data_distribution_score" in message
    assert "robots answered" not in message
    assert {m.metadata.message_type for m in grid.delivered} == {"query"}


def test_query_reply_without_dds_says_what_it_lacks():
    # Prepare: robot 3 forgets 'dds'
    inner = toy_app.make_app(relay=False)

    def app(message: Message, context: Context) -> Message:
        if message.metadata.message_type == "query" and context.node_config["partition-id"] == 3:
            return Message(RecordDict({"metrics": MetricRecord({"num-examples": 10})}), reply_to=message)
        return inner(message, context)

    strategy = MTFGrasp(num_top=2, min_nodes=N)

    # Execute / Assert
    with pytest.raises(ProtocolError, match=rf"query reply of node {toy_app.node_id(3)} lacks \['dds'\].*"
                                            r"must answer 'query' with a MetricRecord"):
        start(strategy, LocalGrid(app, toy_app.node_configs(N)))


def test_client_relay_without_relay_handlers_stops_in_round_one_with_the_hint():
    # Prepare: the toy app with only @app.train() and @app.query()
    grid = LocalGrid(toy_app.make_app(relay=False), toy_app.node_configs(N))
    strategy = MTFGrasp(num_top=2, relay="client", min_nodes=N)

    # Execute
    with pytest.raises(ProtocolError) as caught:
        start(strategy, grid, rounds=3)

    # Assert
    message = str(caught.value)
    assert caught.value.message_type == "train.top"
    assert message.startswith("round 1: the ClientApp of robot ")
    assert 'has no @app.train("top") handler, which relay=\'client\' needs' in message
    assert "works with relay='server'" in message
    assert strategy.history == []  # no round counted


def test_same_client_app_completes_with_server_relay():
    # Prepare
    grid = LocalGrid(toy_app.make_app(relay=False), toy_app.node_configs(N))
    strategy = MTFGrasp(num_top=2, relay="server", min_nodes=N)

    # Execute
    start(strategy, grid)

    # Assert
    assert strategy.history[0].num_updates == N


def test_missing_evaluate_handler_stops_federated_evaluation():
    # Prepare: the toy app answers evaluate; this one does not
    inner = toy_app.make_app(relay=False)

    def app(message: Message, context: Context) -> Message:
        if message.metadata.message_type == "evaluate":
            raise ValueError("No evaluate function registered with name 'default'")
        return inner(message, context)

    strategy = MTFGrasp(num_top=2, relay="server", min_nodes=N, fraction_evaluate=0.5)

    # Execute / Assert
    with pytest.raises(ProtocolError, match=r"has no @app.evaluate\(\) handler, which fraction_evaluate=0.5 needs"):
        start(strategy, LocalGrid(app, toy_app.node_configs(N)))


# ---------------------------------------------------------------------------- a lost tier is not a round
@pytest.mark.parametrize("relay", ["client", "server"])
def test_round_without_any_top_level_update_is_not_completed(relay):
    # Prepare: both top-level robots (1 and 0) always fail; the members alone would still train
    fail = {p: {"fail-on": "always"} for p in (0, 1)}
    grid = LocalGrid(toy_app.make_app(relay=relay == "client"), toy_app.node_configs(N, fail))
    strategy = MTFGrasp(num_top=2, relay=relay, min_nodes=N, max_round_retries=1)

    # Execute / Assert
    with pytest.raises(NotEnoughUpdates, match=r"round 1: every top-level robot's update was lost in each of 2 "
                                               r"attempts; failures: \{'1': 'error reply: .*'0': 'error reply: "):
        start(strategy, grid)
    assert strategy.history == []


def test_round_without_any_low_level_update_is_not_completed():
    # Prepare: every low-level robot (2..6) always fails
    fail = {p: {"fail-on": "always"} for p in range(2, N)}
    grid = LocalGrid(toy_app.make_app(relay=True), toy_app.node_configs(N, fail))
    strategy = MTFGrasp(num_top=2, min_nodes=N, max_round_retries=0)

    # Execute / Assert
    with pytest.raises(NotEnoughUpdates, match=r"round 1: every low-level robot's update was lost in each of 1 "):
        start(strategy, grid)


def test_one_failed_top_level_robot_still_completes_the_round():
    # Prepare: only top-level robot 1 fails; robot 0's tier survives
    grid = LocalGrid(toy_app.make_app(relay=True), toy_app.node_configs(N, {1: {"fail-on": "always"}}))
    strategy = MTFGrasp(num_top=2, min_nodes=N)

    # Execute
    start(strategy, grid)

    # Assert
    (outcome,) = strategy.history
    assert outcome.lost_tiers() == [] and list(outcome.failures) == ["1"]


# ---------------------------------------------------------------------------- waits that cannot succeed
def test_more_min_nodes_than_connect_stops_once_nobody_joins():
    # Prepare: 7 robots exist, 8 are required, the timeout would allow 10 minutes
    grid = LocalGrid(toy_app.make_app(relay=True), toy_app.node_configs(N))
    strategy = MTFGrasp(num_top=2, min_nodes=N + 1, join_patience=1.0)
    started = time.monotonic()

    # Execute
    with pytest.raises(TimeoutError) as caught:
        start(strategy, grid, timeout=600)

    # Assert
    assert time.monotonic() - started < 10
    assert str(caught.value).startswith("only 7 of the 8 required nodes connected, and none joined in the last 1s")
    assert "lower min_nodes" in str(caught.value)


def test_without_patience_the_wait_lasts_the_timeout():
    # Prepare
    grid = LocalGrid(toy_app.make_app(relay=True), toy_app.node_configs(N))
    strategy = MTFGrasp(num_top=2, min_nodes=N + 1, join_patience=None)

    # Execute / Assert
    with pytest.raises(TimeoutError, match=r"^only 7 of the 8 required nodes connected within 1s$"):
        start(strategy, grid, timeout=1)
