"""``gralp-eval``: ``lerobot-eval`` plus the D4RL-normalized score for ``--env.type=adroit|kitchen``.

It takes exactly ``lerobot-eval``'s flags, parses them with LeRobot's own parser into LeRobot's
``EvalPipelineConfig``, runs LeRobot's ``eval_main`` unchanged (so ``eval_info.json`` and the videos are
LeRobot's), then writes ``d4rl_score.json`` beside ``eval_info.json``
(:func:`lerobot_gralp.envs.scores.write_score_file`) and prints the normalized score. For other env
types it is plain ``lerobot-eval``, with one check first: for ``--env.type=robosuite`` it compares the
task, robot, arm controller and control rate the checkpoint's training data were recorded with
(``meta/gralp.json``) with the eval env's and warns, naming both, where they differ (a dataset recorded at
10 Hz or with other controller gains would otherwise be evaluated with actions that mean something else).
With ``--env.type=kitchen`` it first compares the subtasks the
checkpoint's training data was made for (``kitchen_tasks`` in ``meta/gralp.json`` of the dataset named in
the ``train_config.json`` beside the checkpoint) with the subtasks of ``--env.task``, and the data's
observation-noise ratios with the env's (taking the data's ratios when the command sets none), and warns,
naming both, when they differ: kitchen-mixed data
evaluated with the default ``--env.task=complete`` would otherwise score other subtasks than the data's
without a word, and Minari's kitchen data (noise 0.01 / 0.0005) be evaluated under D4RL's 0.1. Example::

    gralp-eval --policy.path=CKPT --env.type=adroit --env.task=pen --eval.n_episodes=25 \\
        --eval.batch_size=5 --seed=0 --output_dir=outputs/eval/pen
"""

# No ``from __future__ import annotations``: LeRobot's ``parser.wrap`` reads the config class from the
# function's annotation object.
import logging
from pathlib import Path

from lerobot.configs import parser
from lerobot.configs.eval import EvalPipelineConfig

from .envs.scores import SCORE_FILE, d4rl_env_of, summary_line, write_score_file

D4RL_ENV_TYPES = ("adroit", "kitchen")


def _data_meta(checkpoint) -> tuple[dict, dict | None, str | None]:
    """(``meta/gralp.json`` of the checkpoint's training data, its train_config dataset record, its root); empty
    when the checkpoint names no dataset or the dataset is not on this machine."""
    from .data.writer import read_gralp_meta
    from .diagnostics import training_record

    record = training_record(checkpoint) if checkpoint else None
    root = (record or {}).get("root")
    if not root or not Path(root).is_dir():
        return {}, record, None
    return read_gralp_meta(root), record, root


def adopt_data_noise(checkpoint, env_cfg) -> bool:
    """Set the kitchen env's observation-noise ratios to the training data's (``meta/gralp.json``) when the
    command left both unset and the data records them; True when it did (logged)."""
    noise = _data_meta(checkpoint)[0].get("observation_noise")
    if not noise or not env_cfg.observation_noise:
        return False
    if env_cfg.robot_noise_ratio is not None or env_cfg.object_noise_ratio is not None:
        return False
    env_cfg.robot_noise_ratio, env_cfg.object_noise_ratio = float(noise["robot"]), float(noise["object"])
    logging.info("kitchen observation noise taken from the training data: robot %g, object %g (%s)",
                 env_cfg.robot_noise_ratio, env_cfg.object_noise_ratio, noise.get("from", "meta/gralp.json"))
    return True


def kitchen_data_mismatches(checkpoint, env_cfg) -> list[str]:
    """Warnings for a kitchen checkpoint whose training data differs from the eval env ``env_cfg``: other
    subtasks than ``env_cfg.task``'s, or other observation-noise ratios. Empty when they agree, and when the
    checkpoint names no dataset, the dataset is not on this machine or records neither."""
    from .envs.d4rl_specs import kitchen_noise_ratios, kitchen_tasks, order_kitchen_tasks

    meta, record, root = _data_meta(checkpoint)
    if root is None:
        return []
    data = f"the checkpoint's training data ({record.get('repo_id')} at {root})"
    warnings = []
    recorded = meta.get("kitchen_tasks")
    if recorded:
        sets = recorded if isinstance(recorded[0], list) else [recorded]
        data_sets = sorted({order_kitchen_tasks(t) for t in sets})
        evaluated = kitchen_tasks(env_cfg.task)
        if data_sets != [evaluated]:
            shown = " / ".join(", ".join(t) for t in data_sets)
            warnings.append(f"{data} was made for the kitchen subtasks [{shown}], but --env.task={env_cfg.task} "
                            f"evaluates [{', '.join(evaluated)}]: the score counts other subtasks than the data's; "
                            "pass the --env.task whose subtasks match the data")
    noise = meta.get("observation_noise")
    if noise:
        robot, obj = kitchen_noise_ratios(env_cfg.observation_noise, env_cfg.robot_noise_ratio,
                                          env_cfg.object_noise_ratio)
        if (robot, obj) != (noise["robot"], noise["object"]):
            warnings.append(f"{data} has observation noise robot {noise['robot']:g} / object {noise['object']:g} "
                            f"({noise.get('from', 'recorded')}), the eval env adds robot {robot:g} / object {obj:g}: "
                            f"pass --env.robot_noise_ratio={noise['robot']:g} "
                            f"--env.object_noise_ratio={noise['object']:g} to evaluate under about the data's noise "
                            "(the object ratio scales D4RL's per-joint amplitudes, gymnasium-robotics' differ)")
    return warnings


def robosuite_data_mismatches(checkpoint, env_cfg) -> list[str]:
    """Warnings for a RoboSuite checkpoint whose training data differs from the eval env ``env_cfg``: another
    task or robot, or another arm controller or control rate (``arm_controller`` and ``control_freq`` in
    ``meta/gralp.json``, which the converters and ``gralp-collect`` write). Datasets written before
    ``arm_controller`` was recorded: ``gralp-collect``'s are compared by their controller's name, robomimic
    conversions by the ``env_args`` they keep, ``gralp-convert robosuite`` ones by rate only (convert again
    for the rest). Empty when they agree, and when the checkpoint names no dataset or the dataset is not on
    this machine."""
    from .data import robosuite_common as rc

    meta, record, root = _data_meta(checkpoint)
    if root is None:
        return []
    data = f"the checkpoint's training data ({record.get('repo_id')} at {root})"
    warnings = [f"{data} is RoboSuite {key} {meta[key]!r}, --env.{key}={getattr(env_cfg, key)!r} evaluates another"
                for key in ("task", "robot") if key in meta and meta[key] != getattr(env_cfg, key)]
    arm, freq = meta.get("arm_controller"), meta.get("control_freq")
    env_kwargs = (meta.get("env_args") or {}).get("env_kwargs") or {}  # robomimic's
    if arm is None and "controller" in meta:
        arm = rc.arm_settings(rc.controller_configs(meta["controller"], meta.get("robot", rc.DEFAULT_ROBOT)))
    elif arm is None:
        arm = rc.arm_settings(env_kwargs.get("controller_configs"))
    if freq is None:
        freq = env_kwargs.get("control_freq")
    diffs = rc.controller_differences(arm, freq, controller=env_cfg.controller,
                                      robot=env_cfg.robot, control_freq=env_cfg.fps)
    warnings += [rc.mismatch_warning(data, key, got, want) for key, (got, want) in diffs.items()]
    return warnings


def data_mismatches(checkpoint, env_cfg) -> list[str]:
    """The warnings of :func:`kitchen_data_mismatches` or :func:`robosuite_data_mismatches` for ``env_cfg``'s
    type (after taking the data's kitchen noise where the command sets none); [] for other env types."""
    if env_cfg.type == "kitchen":
        adopt_data_noise(checkpoint, env_cfg)
        return kitchen_data_mismatches(checkpoint, env_cfg)
    if env_cfg.type == "robosuite":
        return robosuite_data_mismatches(checkpoint, env_cfg)
    return []


@parser.wrap()
def gralp_eval(cfg: EvalPipelineConfig):
    from lerobot.scripts.lerobot_eval import eval_main

    if cfg.env is not None:
        for warning in data_mismatches(cfg.policy.pretrained_path if cfg.policy else None, cfg.env):
            logging.warning(warning)
    eval_main(cfg)
    if cfg.env is None or cfg.env.type not in D4RL_ENV_TYPES:
        return None
    summary = write_score_file(cfg.output_dir, d4rl_env_of(cfg.env.type, cfg.env.task))
    logging.info("wrote %s", f"{cfg.output_dir}/{SCORE_FILE}")
    print(summary_line(summary))
    print(f"D4RL score: {cfg.output_dir}/{SCORE_FILE}")
    return summary


def main() -> None:
    from lerobot.utils.import_utils import register_third_party_plugins
    from lerobot.utils.utils import init_logging

    init_logging()
    register_third_party_plugins()
    gralp_eval()


if __name__ == "__main__":
    main()
