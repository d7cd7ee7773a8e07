"""A lying robot against the real ServerApp and ClientApp (in process, :class:`strategies.LocalGrid`).

Five robots on the tiny synthetic set; robot 4 (low-level) or robot 0 (top-level, a relay) lies
with the lies of :mod:`tests.strategies.hostile_app` wrapped around the real ClientApp. Each run is
compared with a baseline that differs only where the lie is refused: without the liar (query
lies), or with the liar failing that message honestly (reply lies). The run must complete, record
the liar and only the liar, and write the baseline's ``model.pt`` bit for bit.
"""

from __future__ import annotations

import json
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import pytest
import torch
from flwr.app import Context, Message, RecordDict

from mtf_grasp_app.client_app import app as client_app
from mtf_grasp_app.server_app import app as server_app
from strategies import LocalGrid
from tests.helpers import sgd_for_fednova, tiny_run_config
from tests.strategies.hostile_app import lied_reply

NUM_ROBOTS = 5
LOW_LIAR, TOP_LIAR = 4, 0
CONFIG: dict[str, Any] = tiny_run_config(NUM_ROBOTS - 1)


@pytest.fixture(autouse=True)
def _one_thread(monkeypatch):
    monkeypatch.setenv("MTF_GRASP_THREADS", "1")
    torch.set_num_threads(1)


def node_id(partition: int) -> int:
    return 300 + 13 * partition


def lying_app(liar: int, message_type: str, lie: str | None):
    """The real ClientApp; robot ``liar`` lies (``lie``) on ``message_type``, or fails it (``lie`` None)."""

    def app(message: Message, context: Context) -> Message:
        is_liar = context.node_config["partition-id"] == liar and message.metadata.message_type == message_type
        if is_liar and lie is None:
            raise RuntimeError(f"robot {liar} fails {message_type}")
        reply = client_app(message, context)
        return lied_reply(reply, message, lie) if is_liar and not reply.has_error() else reply

    return app


def serve(data_dir: Path, out: Path, name: str, app, absent: int | None = None, **extra: Any) -> dict[str, Any]:
    """Run the ServerApp to its end; return results.json and the final model's state dict."""
    config = {**CONFIG, **sgd_for_fednova(extra.get("strategy", "")), "data-dir": str(data_dir),
              "output-dir": str(out), "run-name": name, **extra}
    nodes = {node_id(p): {"partition-id": p, "num-partitions": NUM_ROBOTS} for p in range(NUM_ROBOTS) if p != absent}
    context = Context(run_id=1, node_id=0, node_config={}, state=RecordDict(), run_config=dict(config))
    server_app(LocalGrid(app, nodes, config), context)
    run_dir = out / name
    res = json.loads((run_dir / "results.json").read_text())
    res["model"] = torch.load(run_dir / "model.pt", map_location="cpu", weights_only=True)["state_dict"]
    return res


def assert_same_model(a: Mapping[str, torch.Tensor], b: Mapping[str, torch.Tensor]) -> None:
    assert list(a) == list(b)
    for key in a:
        assert torch.equal(a[key], b[key]), key


@pytest.fixture(scope="module")
def baselines(tiny_synthetic, tmp_path_factory):
    """Baseline runs, made once per (strategy, liar, message type)."""
    out = tmp_path_factory.mktemp("baselines")
    made: dict[tuple[str, int | None, str], dict[str, Any]] = {}

    def baseline(strategy: str, liar: int, message_type: str) -> dict[str, Any]:
        key = (strategy, liar, message_type)
        if key not in made:
            name = f"{strategy}-{liar}-{message_type}"
            if message_type == "query":  # the federation without the liar
                made[key] = serve(tiny_synthetic, out, name, client_app, absent=liar, strategy=strategy)
            else:
                extra = {"evaluation": "robots"} if message_type == "evaluate" else {}
                made[key] = serve(tiny_synthetic, out, name, lying_app(liar, message_type, None), strategy=strategy,
                                  **extra)
        return made[key]

    return baseline


@pytest.mark.slow
@pytest.mark.parametrize("lie", ["both-huge", "num-examples-inf", "num-examples-negative", "dds-1e9"])
@pytest.mark.parametrize("strategy", ["mtf-avg", "fednova"])
def test_query_lie_leaves_the_liar_out_and_changes_nothing_else(tiny_synthetic, tmp_path, baselines, strategy, lie):
    # Prepare
    honest = baselines(strategy, LOW_LIAR, "query")

    # Execute
    res = serve(tiny_synthetic, tmp_path, "lie", lying_app(LOW_LIAR, "query", lie), strategy=strategy)

    # Assert
    assert res["status"] == "completed" and honest["status"] == "completed"
    assert list(res["excluded-robots"]) == [str(LOW_LIAR)] and "excluded-robots" not in honest
    assert "refused from the ranking" in res["excluded-robots"][str(LOW_LIAR)]
    assert res["ranking"] == honest["ranking"]
    assert [r["failures"] for r in res["rounds"]] == [{}, {}]
    assert_same_model(res["model"], honest["model"])


REPLY_LIES = [  # (strategy, liar, message type, lie)
    ("mtf-nova", LOW_LIAR, "train", "normaliser-inf"),  # would leave a NaN model.pt unscreened
    ("mtf-nova", LOW_LIAR, "train", "normaliser-doubled"),
    ("mtf-nova", LOW_LIAR, "train", "num-examples-inflated"),
    ("mtf-nova", LOW_LIAR, "train", "num-steps-fraction"),
    ("mtf-nova", LOW_LIAR, "train", "npy-header-1e13"),
    ("mtf-nova", LOW_LIAR, "train", "stype-unknown"),
    ("mtf-nova", LOW_LIAR, "train", "weights-1e30"),
    ("mtf-avg", LOW_LIAR, "train", "num-examples-inf"),
    ("mtf-nova", TOP_LIAR, "train.top", "normaliser-1e300"),
    ("mtf-nova", TOP_LIAR, "train.group", "normaliser-inf"),
    ("mtf-nova", TOP_LIAR, "train.aggregate", "normaliser-inf"),
    ("mtf-avg", TOP_LIAR, "train.aggregate", "num-examples-inflated"),
    ("fednova", LOW_LIAR, "train", "normaliser-inf"),
    ("fedavg", LOW_LIAR, "train", "num-examples-inflated"),
]


@pytest.mark.slow
@pytest.mark.parametrize("strategy, liar, message_type, lie", REPLY_LIES)
def test_reply_lie_is_the_liars_recorded_failure_and_nothing_else(tiny_synthetic, tmp_path, baselines, strategy, liar,
                                                                   message_type, lie):
    # Prepare
    honest = baselines(strategy, liar, message_type)

    # Execute
    res = serve(tiny_synthetic, tmp_path, "lie", lying_app(liar, message_type, lie), strategy=strategy)

    # Assert: completed, the liar is each round's one failure (refused by a check, not an error),
    # the honest robots keep their tiers, and model.pt is the baseline's
    assert res["status"] == "completed" and honest["status"] == "completed"
    for entry, baseline in zip(res["rounds"], honest["rounds"], strict=True):
        assert list(entry["failures"]) == [str(liar)] == list(baseline["failures"])
        assert "fails" not in entry["failures"][str(liar)] and "error reply" not in entry["failures"][str(liar)]
        assert entry["updates"] == baseline["updates"]
    assert res["ranking"] == honest["ranking"]
    assert all(torch.isfinite(t).all() for t in res["model"].values() if t.is_floating_point())
    assert_same_model(res["model"], honest["model"])


@pytest.mark.slow
def test_robust_aggregation_is_a_run_config_key(tiny_synthetic, tmp_path):
    # Execute: the relays aggregate their groups by the median too
    res = serve(tiny_synthetic, tmp_path, "median", client_app, **{"robust-aggregation": "median"})
    plain = serve(tiny_synthetic, tmp_path, "plain", client_app)

    # Assert: a different rule, so a different model, from the same honest robots
    assert res["status"] == "completed" and [r["failures"] for r in res["rounds"]] == [{}, {}]
    assert any(not torch.equal(res["model"][k], plain["model"][k]) for k in plain["model"])


@pytest.mark.slow
@pytest.mark.parametrize("lie", ["num-examples-inf", "num-examples-1e12", "accuracy-nan", "accuracy-inf"])
def test_evaluation_lie_on_the_robots_is_left_out_of_the_recorded_accuracy(tiny_synthetic, tmp_path, baselines, lie):
    # Prepare: the server holds no test set, the robots evaluate the global model
    honest = baselines("mtf-avg", LOW_LIAR, "evaluate")

    # Execute
    res = serve(tiny_synthetic, tmp_path, "lie", lying_app(LOW_LIAR, "evaluate", lie), strategy="mtf-avg",
                evaluation="robots")

    # Assert: completed, and each round's accuracy and loss are the baseline's
    assert res["status"] == "completed"
    assert [(r["accuracy"], r["loss"]) for r in res["rounds"]] == [(r["accuracy"], r["loss"]) for r in honest["rounds"]]
    assert_same_model(res["model"], honest["model"])
