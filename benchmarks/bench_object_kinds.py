"""Which kinds of object a model fails on: `mtf-grasp evaluate`'s per-image CSVs grouped by object.

Each image's object is its description in the dataset's ``z.txt`` (Cornell's, and the synthetic
set's, which writes Cornell's layout); on the synthetic set the leading colour word is dropped, so
``green_bowl`` and ``red_bowl`` are both ``bowl``. For every kind it prints the images, the share the
model(s) got right, how many of the failures had no grasp at all (no quality peak above the decoder's
threshold: ``quality`` empty in the CSV), and the kind's share of all failures. Several CSVs (e.g. one
per seed) are pooled.

Usage::

    mtf-grasp evaluate --checkpoint outputs/central-grconvnet-lite-s0 --data-dir /tmp/synth-fresh-s7 \\
        --split all --out /tmp/ev-s0
    python benchmarks/bench_object_kinds.py --data-dir /tmp/synth-fresh-s7 /tmp/ev-s0/per-image.csv \\
        --set-aside bowl cup mug
"""

from __future__ import annotations

import argparse
import csv
import sys
from collections import Counter
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from a checkout, uninstalled

from mtf_grasp_app.data.categories import read_cornell_z_txt  # noqa: E402
from mtf_grasp_app.data.synthetic.objects import COLOURS  # noqa: E402

#: The columns of ``mtf-grasp evaluate``'s per-image CSV that this script reads.
CSV_COLUMNS = {"sample_id", "success", "quality"}


def object_kind(description: str) -> str:
    """The description without a leading colour word (``green_bowl`` -> ``bowl``); others unchanged."""
    colour, _, rest = description.partition("_")
    return rest if rest and colour in COLOURS else description


def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--data-dir", type=Path, required=True,
                        help="the dataset the CSVs scored (its z.txt names each image's object)")
    parser.add_argument("--top", type=int, default=25, help="kinds to print, most failures first (default 25)")
    parser.add_argument("--set-aside", nargs="+", default=[], metavar="KIND",
                        help="also print these kinds' share of the images and failures, and the rest's accuracy")
    parser.add_argument("csvs", type=Path, nargs="+", help="per-image.csv files written by mtf-grasp evaluate")
    return parser.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    kinds = {sample_id: object_kind(entry.description)
             for sample_id, entry in read_cornell_z_txt(args.data_dir / "z.txt").items()}
    images, successes, no_grasp = Counter(), Counter(), Counter()
    for path in args.csvs:
        try:
            handle = path.open(newline="")
        except OSError as error:
            sys.exit(f"{path}: cannot read it ({error.strerror}); give per-image.csv files of mtf-grasp evaluate")
        with handle:
            reader = csv.DictReader(handle)
            missing = sorted(CSV_COLUMNS - set(reader.fieldnames or ()))
            if missing:
                sys.exit(f"{path}:1: no column {', '.join(missing)}; not a per-image.csv of mtf-grasp evaluate")
            for line, row in enumerate(reader, start=2):
                try:
                    kind = kinds[row["sample_id"]]
                except KeyError:
                    sys.exit(f"{path}:{line}: image {row['sample_id']!r} is not in {args.data_dir / 'z.txt'}")
                images[kind] += 1
                successes[kind] += row["success"] == "1"
                no_grasp[kind] += row["quality"] == ""
    total, right = sum(images.values()), sum(successes.values())
    failures = total - right
    print(f"{len(args.csvs)} CSV(s), {total} images of {len(images)} kinds: {100 * right / total:.1f} % right, "
          f"{failures} failures, {sum(no_grasp.values())} of them without a grasp")
    print(f"{'kind':16s} {'images':>6s} {'right':>7s} {'failures':>8s} {'no grasp':>8s} {'of all failures':>15s}")
    for kind in sorted(images, key=lambda k: (successes[k] - images[k], k))[: args.top]:
        failed = images[kind] - successes[kind]
        print(f"{kind:16s} {images[kind]:6d} {100 * successes[kind] / images[kind]:6.1f}% {failed:8d} "
              f"{no_grasp[kind]:8d} {100 * failed / max(failures, 1):14.1f}%")
    if args.set_aside:
        unknown = sorted(set(args.set_aside) - set(images))
        if unknown:
            sys.exit(f"--set-aside: no image of {', '.join(unknown)} in these CSVs")
        aside = sum(images[k] for k in args.set_aside)
        aside_failed = aside - sum(successes[k] for k in args.set_aside)
        rest, rest_right = total - aside, right - (aside - aside_failed)
        print(f"set aside {', '.join(args.set_aside)}: {aside} images ({100 * aside / total:.1f} %), "
              f"{aside_failed} failures ({100 * aside_failed / max(failures, 1):.1f} % of all); the other "
              f"{rest} images: {100 * rest_right / max(rest, 1):.1f} % right")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
