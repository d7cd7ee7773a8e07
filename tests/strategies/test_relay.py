"""The ClientApp helpers of strategies.relay: epochs from the message, and the relay's kept models."""

from __future__ import annotations

import numpy as np
import pytest
from flwr.app import ConfigRecord, Context, Message, RecordDict
from flwr.clientapp import ClientApp

from strategies.local_grid import LocalGrid
from strategies.mtf_grasp import MTFGrasp
from strategies.relay import aggregate_reply, keep_own, keep_seed, kept_seed, local_epochs, max_extrapolation_of
from tests.strategies import toy_app

N = 7


def helper_relay_app() -> ClientApp:
    """The toy app's relay handlers written with the helpers instead of by hand."""
    inner = toy_app.make_app(relay=False)  # query, train, evaluate
    app = ClientApp()

    @app.query()
    def query(msg: Message, context: Context) -> Message:
        return inner(msg, context)

    @app.train()
    def train(msg: Message, context: Context) -> Message:
        return inner(msg, context)

    @app.train("top")
    def train_top(msg: Message, context: Context) -> Message:
        arrays, metrics = toy_app.local_train(msg.content["arrays"], context, local_epochs(msg))
        keep_seed(context, arrays, metrics)
        return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)

    @app.train("group")
    def train_group(msg: Message, context: Context) -> Message:
        arrays, metrics = toy_app.local_train(kept_seed(context), context, local_epochs(msg))
        keep_own(context, arrays, metrics)
        return Message(RecordDict({"metrics": metrics}), reply_to=msg)

    @app.train("aggregate")
    def train_aggregate(msg: Message, context: Context) -> Message:
        return aggregate_reply(msg, context)

    return app


@pytest.mark.parametrize("aggregation", ["fedavg", "fednova"])
def test_helper_relay_gives_the_hand_written_relay_models(aggregation):
    # Prepare: two inner rounds, so the kept seed is also re-seeded from the group model
    def strategy():
        return MTFGrasp(num_top=2, top_epochs=2, low_epochs=3, aggregation=aggregation, num_inner_rounds=2,
                        min_nodes=N)

    by_hand, with_helpers = strategy(), strategy()

    # Execute
    expected = by_hand.start(LocalGrid(toy_app.make_app(relay=True), toy_app.node_configs()),
                             toy_app.initial_arrays(), num_rounds=2, timeout=30)
    result = with_helpers.start(LocalGrid(helper_relay_app(), toy_app.node_configs()),
                                toy_app.initial_arrays(), num_rounds=2, timeout=30)

    # Assert
    for key in ("w", "b"):
        np.testing.assert_array_equal(result.arrays[key].numpy(), expected.arrays[key].numpy())
    assert all(g.aggregated_by == "top-level robot" for o in with_helpers.history for g in o.groups)


def test_local_epochs_reads_the_message_not_the_run_config():
    # Prepare
    LocalGrid(toy_app.make_app(relay=False), {})  # gives messages built here a task identity
    message = Message(RecordDict({"config": ConfigRecord({"local-epochs": 15})}), dst_node_id=1,
                      message_type="train")
    bare = Message(RecordDict({"config": ConfigRecord({"lr": 0.1})}), dst_node_id=1, message_type="train")

    # Execute / Assert
    assert local_epochs(message) == 15
    with pytest.raises(ValueError, match="message 'train' has no 'local-epochs' in its 'config' ConfigRecord"):
        local_epochs(bare)


def test_relay_handlers_out_of_order_say_so():
    # Prepare: train.group before any train.top
    grid = LocalGrid(helper_relay_app(), toy_app.node_configs(1))
    context = grid.contexts[toy_app.node_id(0)]

    # Execute / Assert
    with pytest.raises(RuntimeError, match="nothing kept for train.group: the relay handlers must run in order"):
        kept_seed(context)


def test_the_relay_checks_the_bound_it_is_sent():
    def content(**config):
        return RecordDict({"config": ConfigRecord(config)})

    assert max_extrapolation_of(content()) is None
    assert max_extrapolation_of(content(**{"max-extrapolation": 1.5})) == 1.5
    for bad in (0.5, float("inf"), "1.5"):
        with pytest.raises(ValueError, match="config 'max-extrapolation': max_extrapolation must be"):
            max_extrapolation_of(content(**{"max-extrapolation": bad}))
