"""``gralp-convert`` and ``gralp-collect``: thin entry points (parse, call, report).

Each source format lives in its own module under :mod:`lerobot_gralp.data` and exposes

* ``add_arguments(parser)``: its format-specific flags, and
* ``run(args) -> DatasetSummary``: the conversion / collection itself.

The common flags (``--repo-id``, ``--root``, ``--overwrite``) are added here. On success the command
prints one summary line (episodes, frames, fps, features); on bad input (a
:class:`~lerobot_gralp.data.writer.DataError`, which the validation code raises and which names the file,
key and episode) it prints the error and exits with status 2. Any other exception is a bug in this code,
not a data problem: it propagates as a traceback (exit status 1).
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
    "pointmaze": ("lerobot_gralp.data.pointmaze", "random-goal PointMaze data for the stitching test (maze2d's way)"),
    "metaworld": ("lerobot_gralp.data.metaworld", "MetaWorld's scripted experts through LeRobot's metaworld env"),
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
    except DataError as e:
        print(f"{prog}: error: {e}", file=sys.stderr)
        return 2
    print(summary.line())
    return 0


def convert_main(argv: list[str] | None = None) -> int:
    return _main("gralp-convert", CONVERTERS, "Convert a dataset file to a LeRobotDataset v3.", argv)


def collect_main(argv: list[str] | None = None) -> int:
    return _main("gralp-collect", COLLECTORS, "Collect scripted demonstrations into a LeRobotDataset v3.", argv)


def diagnose_main(argv: list[str] | None = None) -> int:
    """``gralp-diagnose CKPT --repo-id R --root ROOT [--episodes N] [--seed S]``: a checkpoint's health report.

    Prints a short table, then the whole report as one JSON object on the last line (see
    :func:`lerobot_gralp.diagnostics.health_report` for the keys). The chunks are every frame of the episodes
    the checkpoint did not train on (from its ``train_config.json``), or of every episode when it records
    none; the JSON says which (``episodes``, ``held_out``, ``episodes_note``).
    """
    import json

    parser = argparse.ArgumentParser(prog="gralp-diagnose", description=diagnose_main.__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("checkpoint",
                        help="a pretrained_model folder (lerobot-train) or scripts/sweep.py --save DIR/NAME/seedK")
    parser.add_argument("--repo-id", required=True, help="dataset repo id")
    parser.add_argument("--root", required=True, help="dataset folder")
    parser.add_argument("--episodes", type=int, default=None, metavar="N",
                        help="diagnose N of the held-out episodes, drawn with --seed (default: all of them)")
    parser.add_argument("--seed", type=int, default=0, help="seed of the episode draw and of every sample (default 0)")
    args = parser.parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="%(levelname)s %(name)s: %(message)s")
    from .data.writer import DataError

    try:
        report = _diagnose(args)
    except DataError as e:
        print(f"gralp-diagnose: error: {e}", file=sys.stderr)
        return 2
    from .diagnostics import format_report

    print(format_report(report))
    print(f"episodes: {report['episodes_note']}")
    print(json.dumps({k: None if isinstance(v, float) and v != v else v for k, v in report.items()}))  # NaN -> null
    return 0


def _diagnose(args) -> dict:
    from pathlib import Path

    import torch
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.policies.factory import make_pre_post_processors

    from . import diagnostics
    from .data.writer import DataError
    from .modeling_gralp import GralpPolicy
    from .windows import InMemoryWindows, policy_delta_indices

    ckpt = Path(args.checkpoint)
    if not (ckpt / "config.json").is_file():
        raise DataError("no config.json; pass a pretrained_model folder of a GRALP checkpoint", file=ckpt)
    if not (Path(args.root) / "meta" / "info.json").is_file():
        raise DataError("no meta/info.json; --root must be a LeRobotDataset folder", file=args.root)
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    policy = GralpPolicy.from_pretrained(ckpt, dataset_meta=meta)
    policy.eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=str(ckpt))
    episodes, held_out, note = diagnostics.held_out_episodes(
        diagnostics.training_record(ckpt), args.repo_id, args.root, list(meta.episodes["tasks"]))
    if args.episodes is not None and args.episodes < len(episodes):
        pick = torch.randperm(len(episodes), generator=torch.Generator().manual_seed(args.seed))[: args.episodes]
        episodes = sorted(episodes[i] for i in pick.tolist())
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    windows = InMemoryWindows(dataset, policy_delta_indices(policy.config, dataset))
    returns, terminal = diagnostics.dataset_returns(policy, windows)
    frames = torch.nonzero(torch.isin(windows.episode_of, torch.tensor(episodes))).view(-1)
    report = diagnostics.health_report(policy, pre, windows, frames, returns, terminal, seed=args.seed)
    report.update(checkpoint=str(ckpt), train_step=int(policy.train_step), episodes=episodes, held_out=held_out,
                  episodes_note=note)
    return report
