"""Messages that stay short when a fleet of robots fails the same way."""

from __future__ import annotations

from mtf_grasp_app.federation.run import _query_failure


def test_query_failure_of_a_thousand_robots_is_a_count_and_a_few_nodes() -> None:
    node_ids = list(range(10**15, 10**15 + 1000))
    failures = {n: "ValueError: 900 robots [100, 101, 102, 103, 104, …] receive no samples" for n in node_ids[100:]}
    failures.update({n: "no reply to the query within 600s" for n in node_ids[:3]})
    message = _query_failure(97, node_ids, failures, 1000)
    assert message == (
        "only 97 of 1000 robots answered the query, min-robots=1000: "
        "ValueError: 900 robots [100, 101, 102, 103, 104, …] receive no samples "
        "(900 nodes: 1000000000000100, 1000000000000101, 1000000000000102, 1000000000000103, "
        "1000000000000104, …); no reply to the query within 600s "
        "(nodes 1000000000000000, 1000000000000001, 1000000000000002)"
    )


def test_query_failure_with_many_distinct_reasons_names_the_five_commonest() -> None:
    failures = {n: f"OSError: disk {n % 8} full" for n in range(40)}
    failures.update({100 + n: "OSError: disk 3 full" for n in range(10)})
    message = _query_failure(0, list(failures), failures, 50)
    assert message.startswith("only 0 of 50 robots answered the query, min-robots=50: "
                              "OSError: disk 3 full (15 nodes: 3, 11, 19, 27, 35, …); OSError: disk 0 full")
    assert message.endswith("; and 3 other reasons (15 nodes)")
    assert len(message) < 500


# ---------------------------------------------------------------------------- one process, many robots
def test_robots_of_one_process_load_prepare_and_partition_once(tiny_synthetic, monkeypatch) -> None:
    import mtf_grasp_app.data.loading as loading
    import mtf_grasp_app.federation.robot as robot
    from mtf_grasp_app.settings import load_settings

    calls = {"prepare": 0, "shares": 0}
    real_prepare, real_shares = loading.prepare, robot.shares

    def counting_prepare(*args, **kwargs):
        calls["prepare"] += 1
        return real_prepare(*args, **kwargs)

    def counting_shares(*args, **kwargs):
        calls["shares"] += 1
        return real_shares(*args, **kwargs)

    monkeypatch.setattr(loading, "prepare", counting_prepare)
    monkeypatch.setattr(robot, "shares", counting_shares)
    loading.clear_loaded()
    robot._robot_data.cache_clear()
    settings = load_settings({"data-dir": str(tiny_synthetic), "image-size": 32, "partitioning": "iid"},
                             check_paths=False)
    robots = [robot.load_robot_data(settings, {"partition-id": p, "num-partitions": 12}) for p in range(12)]
    assert calls == {"prepare": 1, "shares": 1}
    assert len({id(r.data) for r in robots}) == 1  # one copy of the arrays for all of them
    assert sorted(row for r in robots for row in r.train_rows) == list(range(len(robots[0].data.train)))
    # the memo of load_data cleared (files changed): the shares follow the data loaded afresh
    loading.clear_loaded()
    robot._robot_data.cache_clear()
    robot.load_robot_data(settings, {"partition-id": 0, "num-partitions": 12})
    assert calls == {"prepare": 2, "shares": 2}


# ---------------------------------------------------------------------------- per-node state
def test_a_robot_keeps_its_local_model_only_when_the_run_evaluates_it(tiny_synthetic) -> None:
    from flwr.app import ArrayRecord, ConfigRecord, Message, RecordDict

    from mtf_grasp_app.client_app import LOCAL
    from mtf_grasp_app.client_app import app as client_app
    from mtf_grasp_app.federation.robot import new_model
    from mtf_grasp_app.settings import load_settings
    from strategies import LocalGrid
    from strategies.nodes import evaluate_robots, send_and_receive
    from strategies.protocol import ARRAYS_KEY, CONFIG_KEY, EPOCHS, TRAIN

    for keep in (True, False):
        config = {"data-dir": str(tiny_synthetic), "image-size": 32, "min-robots": 2, "num-top": 1,
                  "evaluate-robots": keep}
        grid = LocalGrid(client_app, {7: {"partition-id": 0, "num-partitions": 2},
                                      8: {"partition-id": 1, "num-partitions": 2}}, config)
        arrays = ArrayRecord(new_model(load_settings(config)).state_dict())
        message = Message(RecordDict({ARRAYS_KEY: arrays, CONFIG_KEY: ConfigRecord({EPOCHS: 1})}),
                          dst_node_id=7, message_type=TRAIN)
        (reply,) = send_and_receive(grid, [message], timeout=120)
        assert not reply.has_error()
        assert (LOCAL in grid.contexts[7].state) is keep
        result = evaluate_robots(grid, {7: "0"}, 60, ConfigRecord({"model": "local"}))["0"]
        if keep:
            assert 0.0 <= float(result["accuracy"]) <= 1.0
        else:
            assert "evaluate-robots = false" in result
