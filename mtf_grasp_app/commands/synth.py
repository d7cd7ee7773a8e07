"""``mtf-grasp synth``: write the built-in synthetic grasp dataset to a folder."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mtf_grasp_app.data.categories import PAPER_CLASSES, class_count_table
from mtf_grasp_app.data.synthetic import generate_synthetic, scaled_class_counts

__all__ = ["configure_parser", "run"]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``mtf-grasp synth``."""
    parser.add_argument("--out", type=Path, required=True, help="dataset folder to create")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    parser.add_argument(
        "--scale",
        type=float,
        default=1.0,
        help="multiply every class count (default 1: 885 images); at least 2 per class",
    )
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Write the synthetic dataset and print what was written (size, time, images per class)."""
    counts = scaled_class_counts(args.scale)
    started = time.monotonic()
    out = generate_synthetic(args.out, seed=args.seed, class_counts=counts, progress=not args.quiet)
    elapsed = time.monotonic() - started
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(f"wrote {sum(counts)} images to {out} ({size / 1e6:.1f} MB, {elapsed:.1f} s)")
    print(class_count_table([c for c, n in zip(PAPER_CLASSES, counts, strict=True) for _ in range(n)]))
    return 0
