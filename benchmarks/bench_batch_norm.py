"""How much of a saved model's held-out accuracy its last batch-norm statistics decide.

Training keeps each batch-norm layer's running mean and variance as a moving average of its last
batches (momentum 0.1: about the last ten batches of eight images), so the last epochs of a run move the
held-out figure even where the cosine schedule has brought the learning rate near zero. For each
``model.pt`` this prints the held-out accuracy as saved and with the statistics recomputed over the
whole training split, unaugmented, in one pass of shuffled batches as training draws them
(:func:`torch.optim.swa_utils.update_bn`: every batch weighted alike; the weights untouched). The
held-out split is the one the model file records, as ``mtf-grasp evaluate`` takes it.

Usage::

    python benchmarks/bench_batch_norm.py --checkpoint DIR [DIR ...] [--data-dir D] [--batch-size 8]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
from pathlib import Path

import torch
from torch.optim.swa_utils import update_bn
from torch.utils.data import DataLoader

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.dataset import GraspDataset  # noqa: E402
from mtf_grasp_app.data.loading import load_data  # noqa: E402
from mtf_grasp_app.grasp.checkpoint import MODEL_FILE, load_model  # noqa: E402
from mtf_grasp_app.grasp.training import evaluate  # noqa: E402
from mtf_grasp_app.settings import settings_from_model  # noqa: E402


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", type=Path, nargs="+", required=True,
                        help="model.pt files, or the folders holding them")
    parser.add_argument("--data-dir", default="",
                        help="the synthetic folder the models were trained on (default: the built-in set)")
    parser.add_argument("--batch-size", type=int, default=8, help="images per statistics batch (default 8)")
    args = parser.parse_args(argv)
    if args.batch_size < 2:
        parser.error(f"--batch-size must be >= 2 (a batch-norm layer needs two images), got {args.batch_size}")
    return args


def recomputed_accuracy(model: torch.nn.Module, train: GraspDataset, test: GraspDataset,
                        batch_size: int, seed: int) -> tuple[float, float]:
    """The held-out accuracy as given and with batch-norm statistics recomputed over ``train``.

    The batches are shuffled (seeded by ``seed``) as training's are, so each mixes objects as a
    training batch does (in the dataset's order consecutive images are views of one object).
    """
    as_saved = evaluate(model, test).accuracy
    loader = DataLoader(train, batch_size=batch_size, shuffle=True, generator=torch.Generator().manual_seed(seed))
    update_bn(loader, model)
    return as_saved, evaluate(model, test).accuracy


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    torch.set_num_threads(1)
    right = {"as saved": 0, "recomputed": 0}
    total = 0
    for checkpoint in args.checkpoint:
        path = checkpoint / MODEL_FILE if checkpoint.is_dir() else checkpoint
        model, meta = load_model(path)
        # the model's held-out split and input, on the folder asked for
        spec = dataclasses.replace(settings_from_model(meta).data, data_dir=str(args.data_dir))
        data = load_data(spec)
        train, test = GraspDataset(data.train, augment=False), GraspDataset(data.test, augment=False)
        as_saved, recomputed = recomputed_accuracy(model, train, test, args.batch_size, spec.seed)
        right["as saved"] += round(as_saved * len(test))
        right["recomputed"] += round(recomputed * len(test))
        total += len(test)
        print(f"{path}: seed {spec.seed}, {len(test)} held out: as saved {as_saved:.1%}, "
              f"statistics recomputed {recomputed:.1%}")
    if len(args.checkpoint) > 1:
        print(f"all {len(args.checkpoint)} models, {total} images: as saved {right['as saved'] / total:.1%} "
              f"({right['as saved']}), statistics recomputed {right['recomputed'] / total:.1%} ({right['recomputed']})")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
