"""``mtf-grasp`` command line.

Each sub-command lives in its own module, which exposes ``configure_parser(parser)`` and
``run(args) -> int``. Modules are imported only when their command runs, so ``mtf-grasp --help``
stays fast (no torch import).

A mistake the user can fix (:class:`~mtf_grasp_app.errors.UserError`: a run-config value, an
argument, a dataset or model file; or a file or folder given that is not there or not readable)
ends in one line, ``mtf-grasp COMMAND: MESSAGE``, and exit status 2. Anything else is a bug and
ends in its traceback; ``mtf-grasp --debug COMMAND ...`` shows the traceback of a user error too.
"""

from __future__ import annotations

import argparse
import importlib
import sys
import traceback

from mtf_grasp_app.errors import UserError

# command name -> (module, one-line help)
COMMANDS: dict[str, tuple[str, str]] = {
    "simulate": ("mtf_grasp_app.commands.simulate", "run the federation in Flower's simulation engine (flwr run)"),
    "deploy-local": ("mtf_grasp_app.commands.deploy_local",
                     "run a real SuperLink and SuperNodes on 127.0.0.1 (flwr run)"),
    "synth": ("mtf_grasp_app.commands.synth", "write the built-in synthetic grasp dataset"),
    "train-central": ("mtf_grasp_app.commands.train_central", "train one model on all training data"),
    "predict": ("mtf_grasp_app.commands.predict", "draw the predicted grasp on an RGB-D image"),
    "evaluate": ("mtf_grasp_app.commands.evaluate",
                 "grasp accuracy of a saved model on a dataset: per-image CSV, summary, worst cases drawn"),
    "check-data": ("mtf_grasp_app.commands.check_data",
                   "check a dataset folder (every bad file and line listed) and draw its grasps"),
    "partition": ("mtf_grasp_app.commands.partition", "print (or write) the robots' data split and their ranking"),
    "experiments": ("mtf_grasp_app.commands.experiments", "run a paper experiment grid, one simulation per cell"),
    "report": ("mtf_grasp_app.commands.report", "tables, CSV and plots of an experiments folder"),
}


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Build the top-level parser; only ``command``'s module is imported."""
    parser = argparse.ArgumentParser(
        prog="mtf-grasp",
        description="MTF-Grasp: multi-tier federated learning for robotic grasp detection.",
    )
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of every error (a mistake in the arguments, the run config or "
                             "the data is otherwise one line)")
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name, (module_name, help_text) in COMMANDS.items():
        sub = subparsers.add_parser(name, help=help_text, description=help_text)
        if name == command:
            importlib.import_module(module_name).configure_parser(sub)
    return parser


def main(argv: list[str] | None = None) -> int:
    """Entry point of ``mtf-grasp``."""
    argv = list(sys.argv[1:] if argv is None else argv)
    command = next((a for a in argv if not a.startswith("-")), None)
    if command not in COMMANDS:
        command = None
    args = build_parser(command).parse_args(argv)
    module = importlib.import_module(COMMANDS[args.command][0])
    try:
        return int(module.run(args) or 0)
    except USER_ERRORS as error:
        if args.debug:
            traceback.print_exc()
        print(f"mtf-grasp {args.command}: {one_line(error)}", file=sys.stderr)
        return 2


#: What ``main`` reports as one line with exit status 2: the project's user errors, and a file or
#: folder that is missing, in the way, or not readable (every path a command opens is one the user
#: gave or one made from it).
USER_ERRORS = (UserError, FileNotFoundError, FileExistsError, IsADirectoryError, NotADirectoryError, PermissionError)


def one_line(error: BaseException) -> str:
    """The error's message on one line (its lines joined); its type where it has no message."""
    lines = [line.strip() for line in str(error).splitlines() if line.strip()]
    return " ".join(lines) or type(error).__name__


if __name__ == "__main__":
    sys.exit(main())
