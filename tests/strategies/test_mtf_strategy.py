"""The MTF-Grasp strategy on an in-process grid with a numpy ClientApp whose training is exact.

Each test has Flower's Prepare / Execute / Assert shape. Expected models are computed by hand from
:mod:`tests.strategies.toy_app`'s training rule, independently of the strategy's code.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest
from flwr.app import ConfigRecord, MetricRecord
from flwr.serverapp.strategy import FedAvg

from strategies.errors import NotEnoughUpdates
from strategies.fednova import FedNova
from strategies.local_grid import LocalGrid
from strategies.mtf_grasp import MTFGrasp
from strategies.protocol import EPOCHS
from tests.strategies import toy_app

N = 7


def grid_for(relay: bool = True, n: int = N, extra: dict | None = None) -> LocalGrid:
    """The toy federation; ``relay`` gives its ClientApp the relay actions (train.top, ...)."""
    return LocalGrid(toy_app.make_app(relay), toy_app.node_configs(n, extra))


def size(pid: int) -> int:
    return sum(toy_app.ROBOTS[pid][0])


def trained(value: float, pid: int, epochs: int) -> float:
    return value + epochs * toy_app.ROBOTS[pid][1] * toy_app.STEP * (pid + 1)


def expected_mtf_avg(ranking, e_t: int, e_r: int, start: float) -> float:
    """One MTF-Grasp-Avg round of the toy app, computed independently on one scalar."""
    key = {r.node_id: int(r.key) for r in ranking.robots}
    group_models, group_sizes = [], []
    for top in ranking.top_level:
        t = key[top.node_id]
        seed = trained(start, t, e_t)
        pids = [t] + [key[m.node_id] for m in ranking.members(top.node_id)]
        weights = [size(p) for p in pids]
        models = [trained(seed, p, e_r) for p in pids]
        group_models.append(np.average(models, weights=weights))
        group_sizes.append(sum(weights))
    return float(np.average(group_models, weights=group_sizes))


def expected_mtf_nova(ranking, e_t: int, e_r: int, start: float) -> float:
    """One MTF-Grasp-Nova round by hand: inner FedNova from the seed, outer FedNova from the global
    model with the relayed normaliser a_top + tau_eff(group)."""
    key = {r.node_id: int(r.key) for r in ranking.robots}
    models, sizes, norms = [], [], []
    for top in ranking.top_level:
        t = key[top.node_id]
        seed, a_top = trained(start, t, e_t), e_t * toy_app.ROBOTS[t][1]
        pids = [t] + [key[m.node_id] for m in ranking.members(top.node_id)]
        p = np.array([size(i) for i in pids], dtype=float)
        p /= p.sum()
        a = np.array([e_r * toy_app.ROBOTS[i][1] for i in pids], dtype=float)
        d = np.array([trained(seed, i, e_r) - seed for i in pids])
        tau_g = (p * a).sum()
        models.append(seed + tau_g * (p * d / a).sum())
        sizes.append(sum(size(i) for i in pids))
        norms.append(a_top + tau_g)
    q = np.array(sizes, dtype=float) / sum(sizes)
    norms = np.array(norms)
    return float(start + (q * norms).sum() * (q * (np.array(models) - start) / norms).sum())


def run(strategy, grid, rounds=1, epochs=None):
    config = ConfigRecord({EPOCHS: epochs}) if epochs is not None else ConfigRecord()
    return strategy.start(grid, toy_app.initial_arrays(), num_rounds=rounds, timeout=30,
                          train_config=config)


@pytest.mark.parametrize("relay", ["client", "server"])
def test_mtf_avg_round_matches_hand_computation(relay):
    # Prepare
    grid = grid_for(relay=relay == "client")
    strategy = MTFGrasp(num_top=2, top_epochs=5, low_epochs=15, relay=relay, min_nodes=N)

    # Execute
    result = run(strategy, grid)

    # Assert
    expected = expected_mtf_avg(strategy.ranking, 5, 15, 0.0)
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, expected), rtol=1e-5)
    np.testing.assert_allclose(result.arrays["b"].numpy(), np.full((2, 2), expected + 1.0), rtol=1e-5)
    outcome = strategy.history[0]
    assert outcome.num_updates == N and all(not g.failures for g in outcome.groups)


def test_ranking_uses_reported_scores_only():
    # Prepare
    grid = grid_for()
    strategy = MTFGrasp(num_top=2, min_nodes=N)

    # Execute
    run(strategy, grid)

    # Assert
    by_key = {r.key: r for r in strategy.ranking.robots}
    assert by_key["1"].dds == pytest.approx(216 / 88)
    assert by_key["2"].dds == pytest.approx(105 / 100)
    # IS = 0.5*DDS + 0.5*DQS; robot 1 (216 samples, DDS 2.45) and robot 0 (DDS 3, 90 samples)
    assert [r.key for r in strategy.ranking.top_level] == ["1", "0"]
    queries = [m for m in grid.delivered if m.metadata.message_type == "query"]
    assert len(queries) == N and all(len(m.content.array_records) == 0 for m in queries)


@pytest.mark.parametrize("relay", ["client", "server"])
def test_logical_bytes_are_two_n_theta(relay):
    # Prepare
    grid = grid_for(relay=relay == "client")
    strategy = MTFGrasp(num_top=2, relay=relay, min_nodes=N)

    # Execute
    run(strategy, grid, rounds=2)

    # Assert
    theta = toy_app.initial_arrays().count_bytes()
    for outcome in strategy.history:
        assert outcome.logical_bytes == 2 * N * theta
        # relaying through the SuperLink: seeds come up and members' models go down again
        assert outcome.physical_bytes == (3 * N if relay == "client" else 2 * N + 2 * 2) * theta


def test_every_robot_its_own_group_without_top_epochs_is_fedavg():
    # Prepare
    mtf = MTFGrasp(num_top=N, top_epochs=0, low_epochs=15, min_nodes=N)
    fedavg = FedAvg(min_available_nodes=N)

    # Execute
    mtf_result = run(mtf, grid_for())
    fedavg_result = run(fedavg, grid_for(), epochs=15)

    # Assert
    for k in ("w", "b"):
        np.testing.assert_allclose(mtf_result.arrays[k].numpy(), fedavg_result.arrays[k].numpy(), rtol=1e-6)


def test_mtf_nova_with_one_group_per_robot_is_fednova():
    # Prepare
    mtf = MTFGrasp(num_top=N, top_epochs=0, low_epochs=3, aggregation="fednova", min_nodes=N)
    nova = FedNova(min_available_nodes=N)

    # Execute
    a = run(mtf, grid_for())
    b = run(nova, grid_for(), epochs=3)

    # Assert
    np.testing.assert_allclose(a.arrays["w"].numpy(), b.arrays["w"].numpy(), rtol=1e-6)


def test_fednova_by_hand_on_toy_app():
    # Prepare
    nova = FedNova(min_available_nodes=N)
    p = np.array([size(i) for i in range(N)], dtype=float)
    p /= p.sum()
    tau = np.array([2 * toy_app.ROBOTS[i][1] for i in range(N)], dtype=float)
    delta = np.array([trained(0.0, i, 2) for i in range(N)])
    expected = (p * tau).sum() * (p * delta / tau).sum()

    # Execute
    result = run(nova, grid_for(), epochs=2)

    # Assert
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, expected), rtol=1e-5)
    # and it is not FedAvg here: step counts differ between robots
    assert not np.isclose(expected, (p * delta).sum())


def test_bounded_fednova_by_hand_on_toy_app():
    # Prepare: the same round with FedNova's step bounded so that the updates weigh at most 1.1x
    nova = FedNova(min_available_nodes=N, max_extrapolation=1.1)
    p = np.array([size(i) for i in range(N)], dtype=float)
    p /= p.sum()
    tau = np.array([2 * toy_app.ROBOTS[i][1] for i in range(N)], dtype=float)
    delta = np.array([trained(0.0, i, 2) for i in range(N)])
    assert (p * tau).sum() * (p / tau).sum() > 1.1  # the paper's step weighs them more: the bound acts
    expected = 1.1 / (p / tau).sum() * (p * delta / tau).sum()

    # Execute
    result = run(nova, grid_for(), epochs=2)

    # Assert
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, expected), rtol=1e-5)
    assert nova.last_extrapolation == pytest.approx(1.1)
    assert nova.last_tau_eff == pytest.approx(1.1 / (p / tau).sum())


@pytest.mark.parametrize("bound", [0.5, float("nan"), "2"])
def test_fednova_refuses_a_bound_below_one(bound):
    with pytest.raises(ValueError, match="max_extrapolation"):
        FedNova(max_extrapolation=bound)
    with pytest.raises(ValueError, match="^MTFGrasp: max_extrapolation"):
        MTFGrasp(num_top=2, min_nodes=N, aggregation="fednova", max_extrapolation=bound)


def test_relays_bound_fednovas_step_as_the_server_does():
    # Prepare: MTF-Grasp-Nova with the strongest bound, groups aggregated by the top-level robots
    # (told in the train.aggregate config) and, for comparison, on the server
    def run_mtf(relay: bool, max_extrapolation: float | None):
        strategy = MTFGrasp(num_top=2, min_nodes=N, aggregation="fednova", relay="client" if relay else "server",
                            max_extrapolation=max_extrapolation)
        grid = grid_for(relay=relay)
        return strategy, grid, run(strategy, grid, rounds=2)

    # Execute
    relayed, grid, bounded = run_mtf(True, 1.0)
    _, _, on_server = run_mtf(False, 1.0)
    _, plain_grid, paper = run_mtf(True, None)

    # Assert: the relays read the bound, their group models (and the normalisers they report,
    # which the server recomputes: no failure) are the server's own
    aggregates = [m for m in grid.delivered if m.metadata.message_type == "train.aggregate"]
    assert aggregates and all(m.content["config"]["max-extrapolation"] == 1.0 for m in aggregates)
    assert all(not outcome.failures for outcome in relayed.history)
    for key in ("w", "b"):
        np.testing.assert_allclose(bounded.arrays[key].numpy(), on_server.arrays[key].numpy(), rtol=1e-6)
    assert not np.allclose(bounded.arrays["w"].numpy(), paper.arrays["w"].numpy())  # the bound acted
    plain_aggregates = [m for m in plain_grid.delivered if m.metadata.message_type == "train.aggregate"]
    assert all("max-extrapolation" not in m.content["config"] for m in plain_aggregates)


def test_foreign_client_app_with_plain_train_and_query():
    # Prepare: relay=False, the toy app has only @app.train() and @app.query()
    grid = grid_for(relay=False)
    strategy = MTFGrasp(num_top=2, relay="server", min_nodes=N)

    # Execute
    result = run(strategy, grid, rounds=2)

    # Assert
    assert len(strategy.history) == 2 and all(o.num_updates == N for o in strategy.history)
    assert {m.metadata.message_type for m in grid.delivered} == {"query", "train"}
    # two rounds of the same arithmetic as the relayed version
    expected = expected_mtf_avg(strategy.ranking, 5, 15, 0.0)
    expected = expected_mtf_avg(strategy.ranking, 5, 15, expected)
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, expected), rtol=1e-5)


def test_low_level_failure_is_left_out_and_recorded():
    # Prepare
    grid = grid_for(extra={4: {"fail-on": "always"}})
    strategy = MTFGrasp(num_top=2, min_nodes=N)

    # Execute
    run(strategy, grid)

    # Assert
    failures = strategy.history[0].to_dict()["failures"]
    assert list(failures) == ["4"] and "configured to fail" in failures["4"]
    assert strategy.history[0].num_updates == N - 1


def test_nan_update_is_rejected():
    # Prepare
    grid = grid_for(extra={5: {"poison": True}})
    strategy = MTFGrasp(num_top=2, min_nodes=N)

    # Execute
    result = run(strategy, grid)

    # Assert
    assert "NaN" in strategy.history[0].to_dict()["failures"]["5"]
    assert np.isfinite(result.arrays["w"].numpy()).all()


def test_offline_robot_times_out():
    # Prepare: robot 6 vanishes after ranking
    grid = grid_for()
    strategy = MTFGrasp(num_top=2, min_nodes=N, phase_timeout=0.5, poll_interval=0.05)
    strategy.rank(grid, timeout=5)
    grid.offline.add(toy_app.node_id(6))

    # Execute
    new, outcome = strategy.run_round(grid, 1, toy_app.initial_arrays(), ConfigRecord(), timeout=5)

    # Assert
    assert new is not None
    assert "no reply" in outcome.to_dict()["failures"]["6"]


def test_not_enough_updates_stops_the_run():
    # Prepare
    everyone_fails = {pid: {"fail-on": "always"} for pid in range(N)}
    strategy = MTFGrasp(num_top=2, min_nodes=N, min_updates=1, max_round_retries=1)

    # Execute / Assert
    with pytest.raises(NotEnoughUpdates, match="round 1"):
        run(strategy, grid_for(extra=everyone_fails))


@pytest.mark.parametrize("relay", ["client", "server"])
def test_mtf_nova_round_matches_hand_computation(relay):
    # Prepare
    strategy = MTFGrasp(num_top=2, top_epochs=2, low_epochs=3, aggregation="fednova", relay=relay, min_nodes=N)

    # Execute
    result = run(strategy, grid_for(relay=relay == "client"))

    # Assert
    expected = expected_mtf_nova(strategy.ranking, 2, 3, 0.0)
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, expected), rtol=1e-5)
    # not the same as MTF-Grasp-Avg on this data
    assert not np.isclose(expected, expected_mtf_avg(strategy.ranking, 2, 3, 0.0))


def test_inner_rounds_reseed_the_group():
    # Prepare
    strategy = MTFGrasp(num_top=2, top_epochs=1, low_epochs=2, num_inner_rounds=2, min_nodes=N)

    # Execute
    result = run(strategy, grid_for())

    # Assert
    key = {r.node_id: int(r.key) for r in strategy.ranking.robots}
    models, sizes = [], []
    for top in strategy.ranking.top_level:
        t = key[top.node_id]
        pids = [t] + [key[m.node_id] for m in strategy.ranking.members(top.node_id)]
        w = [size(i) for i in pids]
        model = trained(0.0, t, 1)
        for _ in range(2):
            model = np.average([trained(model, i, 2) for i in pids], weights=w)
        models.append(model)
        sizes.append(sum(w))
    np.testing.assert_allclose(result.arrays["w"].numpy(), np.full(3, np.average(models, weights=sizes)), rtol=1e-5)
    theta = toy_app.initial_arrays().count_bytes()
    assert strategy.history[0].logical_bytes == (2 * N + 2 * (N - 2)) * theta  # one extra seed/upload per member


def test_federated_evaluation_is_weighted_by_num_examples():
    # Prepare: every robot evaluates; the toy app replies accuracy = partition id / 10
    strategy = MTFGrasp(num_top=2, min_nodes=N, fraction_evaluate=1.0)
    weights = np.array([size(p) for p in range(N)], dtype=float)

    # Execute
    result = run(strategy, grid_for())

    # Assert
    metrics = result.evaluate_metrics_clientapp[1]
    assert metrics["accuracy"] == pytest.approx(float(np.average(np.arange(N) / 10, weights=weights)))


def test_evaluate_metrics_aggr_fn_replaces_the_weighted_mean():
    # Prepare
    seen = []

    def best_accuracy(records, weighting_key):
        seen.append(weighting_key)
        return type(records[0]["metrics"])({"accuracy": max(float(r["metrics"]["accuracy"]) for r in records)})

    strategy = MTFGrasp(num_top=2, min_nodes=N, fraction_evaluate=1.0, evaluate_metrics_aggr_fn=best_accuracy)

    # Execute
    result = run(strategy, grid_for())

    # Assert
    assert result.evaluate_metrics_clientapp[1]["accuracy"] == pytest.approx(0.6)
    assert seen == ["num-examples"]


def test_constructor_is_keyword_only():
    # Execute / Assert
    with pytest.raises(TypeError):
        MTFGrasp(2)  # type: ignore[misc]


def test_start_logs_round_evaluations_and_the_final_summary_as_flower_does(caplog):
    # Prepare
    strategy = MTFGrasp(num_top=2, min_nodes=N, fraction_evaluate=1.0)

    def evaluate_fn(server_round, arrays):
        return MetricRecord({"accuracy": 0.5 + server_round / 10})

    # Execute
    with caplog.at_level(logging.INFO):
        strategy.start(grid_for(), toy_app.initial_arrays(), num_rounds=2, timeout=30, evaluate_fn=evaluate_fn)

    # Assert: the lines of flwr.serverapp.strategy.Strategy.start, in its order
    lines = [r.getMessage() for r in caplog.records]
    assert "\t├── Number of rounds: 2" in lines
    assert lines.count("Global evaluation") == 2
    assert "\t└──> MetricRecord: {'accuracy': 0.7}" in lines
    assert sum(line.startswith("\t└──> Aggregated MetricRecord: {'num-groups': 2") for line in lines) == 2
    assert sum(line.startswith("\t└──> Aggregated MetricRecord: {'accuracy'") for line in lines) == 2
    final = lines.index("Final results:")
    assert lines[final - 2].startswith("Strategy execution finished in ")
    assert "\tServerApp-side Evaluate Metrics:" in lines[final:]
