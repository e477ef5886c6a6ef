"""``gralp-convert`` and ``gralp-collect``: thin entry points (parse, call, report).

Each source format lives in its own module under :mod:`lerobot_gralp.data` and exposes

* ``add_arguments(parser)``: its format-specific flags, and
* ``run(args) -> DatasetSummary``: the conversion / collection itself.

The common flags (``--repo-id``, ``--root``, ``--overwrite``) are added here. On success the command
prints one summary line (episodes, frames, fps, features); on bad input it prints the error, which
names the file, key and episode, and exits with status 2.
"""

from __future__ import annotations

import argparse
import importlib
import logging
import sys

CONVERTERS = {
    "robosuite": ("lerobot_gralp.data.robosuite_demo", "robosuite demo.hdf5 (simulator states + actions, replayed)"),
    "robomimic": ("lerobot_gralp.data.robomimic", "robomimic low-dim hdf5"),
    "d4rl": ("lerobot_gralp.data.d4rl", "D4RL hdf5 (Adroit pen/door/hammer/relocate, kitchen)"),
    "minari": ("lerobot_gralp.data.minari", "local Minari dataset folder"),
}
COLLECTORS = {
    "robosuite": ("lerobot_gralp.data.collect", "scripted RoboSuite experts (Lift, PickPlaceCan)"),
}


def _build_parser(prog: str, commands: dict[str, tuple[str, str]], description: str) -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog=prog, description=description)
    sub = parser.add_subparsers(dest="source", required=True, metavar="SOURCE")
    for name, (module_name, help_text) in commands.items():
        p = sub.add_parser(name, help=help_text, description=help_text)
        p.set_defaults(_module=module_name)
        module = importlib.import_module(module_name)
        module.add_arguments(p)
        p.add_argument("--repo-id", required=True, help="dataset repo id, e.g. local/lift")
        p.add_argument("--root", required=True, help="output folder of the LeRobotDataset")
        p.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --root")
    return parser


def _main(prog: str, commands: dict, description: str, argv: list[str] | None) -> int:
    from .data.writer import DataError

    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    args = _build_parser(prog, commands, description).parse_args(argv)
    module = importlib.import_module(args._module)
    try:
        summary = module.run(args)
    except (DataError, FileExistsError, FileNotFoundError, KeyError, ValueError) as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    print(summary.line())
    return 0


def convert_main(argv: list[str] | None = None) -> int:
    return _main("gralp-convert", CONVERTERS, "Convert a dataset file to a LeRobotDataset v3.", argv)


def collect_main(argv: list[str] | None = None) -> int:
    return _main("gralp-collect", COLLECTORS, "Collect scripted demonstrations into a LeRobotDataset v3.", argv)
