"""quickstart-mtf: the ServerApp, MTFGrasp where Flower's quickstart has FedAvg."""

from __future__ import annotations

import json
from pathlib import Path

import torch
from flwr.app import ArrayRecord, ConfigRecord, Context, MetricRecord
from flwr.serverapp import Grid, ServerApp

from quickstart_mtf.task import Net, load_centralized_dataset, test
from strategies import MTFGrasp

app = ServerApp()


@app.main()
def main(grid: Grid, context: Context) -> None:
    """Rank the robots, run the rounds of both tiers, save the model and what each round did."""
    config = context.run_config
    strategy = MTFGrasp(
        num_top=int(config["num-top"]),
        top_epochs=int(config["top-epochs"]),
        low_epochs=int(config["low-epochs"]),
        relay=str(config["relay"]),
        min_nodes=int(config["min-nodes"]),
        fraction_evaluate=float(config["fraction-evaluate"]),
    )
    result = strategy.start(
        grid=grid,
        initial_arrays=ArrayRecord(Net().state_dict()),
        num_rounds=int(config["num-server-rounds"]),
        timeout=float(config["timeout"]),
        train_config=ConfigRecord({"lr": float(config["lr"])}),
        evaluate_fn=global_evaluate,
    )
    out = Path(str(config["output-dir"]))
    out.mkdir(parents=True, exist_ok=True)
    torch.save(result.arrays.to_torch_state_dict(), out / "final_model.pt")
    (out / "rounds.json").write_text(json.dumps([o.to_dict() for o in strategy.history], indent=1))


def global_evaluate(server_round: int, arrays: ArrayRecord) -> MetricRecord:
    """Evaluate the global model on the server's balanced test set."""
    model = Net()
    model.load_state_dict(arrays.to_torch_state_dict())
    loss, accuracy = test(model, load_centralized_dataset())
    return MetricRecord({"accuracy": accuracy, "loss": loss})
