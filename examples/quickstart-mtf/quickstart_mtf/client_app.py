"""quickstart-mtf: the ClientApp, one handler per message type MTFGrasp sends.

``query``, ``train`` and ``evaluate`` are all that ``relay="server"`` needs. The three relay
handlers at the end (``train.top``, ``train.group``, ``train.aggregate``) let a top-level robot
aggregate its own group, for ``relay="client"``.
"""

from __future__ import annotations

from flwr.app import ArrayRecord, Context, Message, MetricRecord, RecordDict
from flwr.clientapp import ClientApp

from quickstart_mtf.task import Net, label_counts, load_data
from quickstart_mtf.task import test as test_fn
from quickstart_mtf.task import train as train_fn
from strategies.protocol import DDS, NUM_EXAMPLES, NUM_STEPS
from strategies.ranking import data_distribution_score
from strategies.relay import aggregate_reply, keep_own, keep_seed, kept_seed, local_epochs

app = ClientApp()


@app.query()
def query(msg: Message, context: Context) -> Message:
    """Report the robot's sample count and data distribution score (never its labels)."""
    partition_id = int(context.node_config["partition-id"])
    counts = label_counts(partition_id)
    metrics = MetricRecord({
        NUM_EXAMPLES: sum(counts),
        DDS: data_distribution_score(counts),
        "partition-id": partition_id,  # names the robot in the server's logs and results
    })
    return Message(RecordDict({"metrics": metrics}), reply_to=msg)


def train_from(arrays: ArrayRecord, msg: Message, context: Context) -> tuple[ArrayRecord, MetricRecord]:
    """Train a model loaded from ``arrays`` for the epochs the message asks for."""
    model = Net()
    model.load_state_dict(arrays.to_torch_state_dict())
    trainloader, _ = load_data(int(context.node_config["partition-id"]), int(context.run_config["batch-size"]))
    loss, steps = train_fn(model, trainloader, local_epochs(msg), float(msg.content["config"]["lr"]))
    metrics = MetricRecord({"train-loss": loss, NUM_EXAMPLES: len(trainloader.dataset), NUM_STEPS: steps})
    return ArrayRecord(model.state_dict()), metrics


@app.train()
def train(msg: Message, context: Context) -> Message:
    """Train the received model on local data."""
    arrays, metrics = train_from(msg.content["arrays"], msg, context)
    return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)


@app.evaluate()
def evaluate(msg: Message, context: Context) -> Message:
    """Evaluate the received model on local test data."""
    model = Net()
    model.load_state_dict(msg.content["arrays"].to_torch_state_dict())
    _, testloader = load_data(int(context.node_config["partition-id"]), int(context.run_config["batch-size"]))
    loss, accuracy = test_fn(model, testloader)
    metrics = MetricRecord({"loss": loss, "accuracy": accuracy, NUM_EXAMPLES: len(testloader.dataset)})
    return Message(RecordDict({"metrics": metrics}), reply_to=msg)


# relay="client": a top-level robot trains its group's seed, continues from it, aggregates its group.
@app.train("top")
def train_top(msg: Message, context: Context) -> Message:
    """Train the global model and keep the result as the group's seed."""
    arrays, metrics = train_from(msg.content["arrays"], msg, context)
    keep_seed(context, arrays, metrics)
    return Message(RecordDict({"arrays": arrays, "metrics": metrics}), reply_to=msg)


@app.train("group")
def train_group(msg: Message, context: Context) -> Message:
    """Continue from the kept seed (the message carries no model); keep the model, reply metrics."""
    arrays, metrics = train_from(kept_seed(context), msg, context)
    keep_own(context, arrays, metrics)
    return Message(RecordDict({"metrics": metrics}), reply_to=msg)


@app.train("aggregate")
def train_aggregate(msg: Message, context: Context) -> Message:
    """Aggregate the kept model with the members' models the message carries."""
    return aggregate_reply(msg, context)
