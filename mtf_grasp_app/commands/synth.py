"""``mtf-grasp synth``: write the built-in synthetic grasp dataset, to a folder or into the cache."""

from __future__ import annotations

import argparse
import time
from pathlib import Path

from mtf_grasp_app.data.categories import PAPER_CLASSES, class_count_table
from mtf_grasp_app.data.synthetic import (
    DEFAULT_GENERATOR_VERSION,
    DEFAULT_IMAGES,
    GENERATOR_VERSIONS,
    MAX_IMAGES,
    class_counts_for_images,
    ensure_synthetic,
    generate_synthetic,
    scaled_class_counts,
    synthetic_cache_folder,
)
from mtf_grasp_app.errors import ArgumentError

__all__ = ["configure_parser", "run"]


def configure_parser(parser: argparse.ArgumentParser) -> None:
    """Options of ``mtf-grasp synth``."""
    parser.add_argument("--out", type=Path, default=None,
                        help="dataset folder to create (default: the cache folder of this size and seed, kept "
                             "if already there; runs read seed 0's, the built-in set)")
    parser.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    size = parser.add_mutually_exclusive_group()
    size.add_argument("--num-images", type=int, default=None,
                      help=f"images in all, in the paper's class proportions (default {DEFAULT_IMAGES}; "
                           f"at most {MAX_IMAGES}); with seed 0 it is the set a run with run config "
                           "'synthetic-images' of the same size reads")
    size.add_argument("--scale", type=float, default=None,
                      help="multiply every class count instead (at least 2 per class; needs --out)")
    parser.add_argument("--generator-version", type=int, choices=GENERATOR_VERSIONS,
                        default=DEFAULT_GENERATOR_VERSION,
                        help=f"label version (default {DEFAULT_GENERATOR_VERSION}); 2: the same images with "
                             "every round rim labelled all around; 3: with every look-alike grasp labelled "
                             "(docs/data.md); with seed 0 it is the built-in set of run config "
                             "'synthetic-version'")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    """Write the synthetic dataset and print what was written (size, time, images per class)."""
    started = time.monotonic()
    if args.scale is not None and args.out is None:
        raise ArgumentError("--scale needs --out (the cache holds sizes given by --num-images)")
    try:
        if args.scale is not None:
            counts = scaled_class_counts(args.scale)
        else:
            counts = class_counts_for_images(DEFAULT_IMAGES if args.num_images is None else args.num_images)
    except ValueError as err:
        raise ArgumentError(f"{'--scale' if args.scale is not None else '--num-images'}: {err}") from None
    what = "wrote {n} images to {out}"
    if args.out is not None:
        out = generate_synthetic(args.out, seed=args.seed, class_counts=counts, progress=not args.quiet,
                                 version=args.generator_version)
    else:
        cached = synthetic_cache_folder(args.seed, sum(counts), version=args.generator_version)
        if (cached / "synthetic.json").is_file():
            what = "{n} images already in the cache at {out}"
        out = ensure_synthetic(seed=args.seed, num_images=sum(counts), progress=not args.quiet,
                               version=args.generator_version)
    elapsed = time.monotonic() - started
    size = sum(f.stat().st_size for f in out.rglob("*") if f.is_file())
    print(what.format(n=sum(counts), out=out) + f" ({size / 1e6:.1f} MB, {elapsed:.1f} s)")
    print(class_count_table([c for c, n in zip(PAPER_CLASSES, counts, strict=True) for _ in range(n)]))
    return 0
