"""The inputs' scale and what it does to SGD's first layer (docs/experiments.md, "SGD's plateau").

    python benchmarks/bench_input_scale.py --run-config conf/laptop.toml

Prints, for the run config's training split (no augmentation), the standard deviation of each input
channel (depth, R, G, B) over all pixels, and the mean per image. Then, for each model and seed, the
ratio at initialisation of the first layer's depth-filter gradient norm to the largest output head's,
on the first training batch, with the input as the preprocessing leaves it and standardised
(``standardise-input``): SGD moves a weight in proportion to its gradient, so a ratio of a few percent
is a layer that barely learns.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.commands.options import read_run_config_args
from mtf_grasp_app.data.dataset import GraspDataset
from mtf_grasp_app.data.loading import load_data
from mtf_grasp_app.grasp.models import build_model
from mtf_grasp_app.grasp.training import grasp_loss
from mtf_grasp_app.settings import load_settings

CHANNELS = ("depth", "R", "G", "B")


def depth_to_heads_ratio(name: str, seed: int, x: torch.Tensor, y: torch.Tensor, standardise_input: bool) -> float:
    """First-layer depth-filter gradient norm over the largest head's, at init (seeded)."""
    torch.manual_seed(seed)
    model = build_model(name, standardise_input=standardise_input)
    grasp_loss(model(x), y).backward()
    weights = [(n, p) for n, p in model.named_parameters() if n.endswith("weight")]
    heads = max(p.grad.norm().item() for n, p in weights if ".heads." in f".{n}")
    return weights[0][1].grad[:, 0].norm().item() / heads


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--run-config", action="append", default=[], metavar="FILE|K=V")
    parser.add_argument("--models", nargs="+", default=["ggcnn-lite", "ggcnn"])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    args = parser.parse_args()
    torch.set_num_threads(1)

    settings = load_settings(read_run_config_args(args.run_config))
    train = GraspDataset(load_data(settings.data).train, augment=False)
    inputs = torch.stack([train[i][0] for i in range(len(train))])
    stds = inputs.transpose(0, 1).reshape(len(CHANNELS), -1).std(dim=1)
    per_image = inputs.std(dim=(2, 3)).mean(dim=0)
    print(f"{len(train)} training images at {settings.image_size} px")
    for channel, std, image_std in zip(CHANNELS, stds, per_image, strict=True):
        print(f"  {channel:5s} std {std:.4f} (per image, mean {image_std:.4f})")

    x, y = map(torch.stack, zip(*(train[i] for i in range(settings.batch_size)), strict=True))
    print(f"first-layer depth gradient / largest head's, at init, first batch of {len(x)}:")
    print(f"  {'model':11s} {'seed':>4s} {'as preprocessed':>16s} {'standardised':>13s}")
    for name in args.models:
        for seed in args.seeds:
            plain = depth_to_heads_ratio(name, seed, x, y, standardise_input=False)
            standardised = depth_to_heads_ratio(name, seed, x, y, standardise_input=True)
            print(f"  {name:11s} {seed:4d} {plain:16.3f} {standardised:13.3f}")


if __name__ == "__main__":
    main()
