"""The evaluation protocol: which seeds choose settings, which seeds report them, which episodes are held out.

Everything a script here picks (defaults, step counts, acting modes, checkpoints) is picked on
**validation** episodes of the environment; numbers are reported only on **test** episodes, with the
settings frozen before the test seeds are run. ``docs/method.md`` ("Evaluation protocol") states the rules;
this module is the one place that holds the numbers, so every script uses the same ones.

* Environment seeds: episode ``i`` of a validation run resets the env with ``VALIDATION_SEED + i``, of a test
  run with ``TEST_SEED + i`` (``lerobot-eval --seed=S`` seeds its episodes ``S, S + 1, ...`` the same way).
  The validation range starts at 100000, the seeds every earlier measurement of this project used.
* Training seeds: headline numbers train ``len(TRAINING_SEEDS)`` models with different seeds (model
  initialisation, data order, the per-step noise) and report mean +- std over them with the per-seed values.
* Held-out episodes: the dataset is split by episode with LeRobot's own rule (``--dataset.eval_split``,
  :func:`split_episodes`): the last ``ceil(n * eval_split)`` episodes of each task are held out. Diagnostics
  (``gralp-diagnose``) read held-out episodes only.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

#: First env seed of validation episodes (choose settings here).
VALIDATION_SEED = 100_000
#: First env seed of test episodes (report here, settings frozen).
TEST_SEED = 200_000
#: Training seeds of a headline number.
TRAINING_SEEDS = (0, 1, 2)
#: Test episodes per training seed for a headline number.
TEST_EPISODES = 50
#: Share of each task's episodes held out for diagnostics (``lerobot-train --dataset.eval_split``).
EVAL_SPLIT = 0.1


def first_seed(split: str) -> int:
    """The first env seed of ``split`` ("validation" or "test")."""
    if split == "validation":
        return VALIDATION_SEED
    if split == "test":
        return TEST_SEED
    raise ValueError(f"split must be 'validation' or 'test'; got {split!r}")


def split_episodes(episode_tasks: Sequence[Sequence[str]], eval_split: float,
                   episodes: Sequence[int] | None = None) -> tuple[list[int], list[int]]:
    """(training, held-out) episode indices, exactly as ``lerobot-train --dataset.eval_split`` splits them.

    ``episode_tasks[i]`` is episode i's task list (``LeRobotDatasetMetadata.episodes["tasks"]``);
    ``episodes`` restricts the split to a subset (``--dataset.episodes``). Per task (the episode's first
    task), in episode order, the last ``ceil(n * eval_split)`` episodes are held out
    (``lerobot.datasets.factory.make_train_eval_datasets``).
    """
    if not 0.0 <= eval_split < 1.0:
        raise ValueError(f"eval_split must be in [0, 1); got {eval_split}")
    base = list(range(len(episode_tasks))) if episodes is None else list(episodes)
    if eval_split == 0.0:
        return base, []
    by_task: dict[str, list[int]] = {}
    for ep in base:
        tasks = episode_tasks[ep]
        by_task.setdefault(tasks[0] if tasks else "", []).append(ep)
    train, held_out = [], []
    for eps in by_task.values():
        n_held = math.ceil(len(eps) * eval_split)
        train.extend(eps[: len(eps) - n_held])
        held_out.extend(eps[len(eps) - n_held:])
    if not train:
        raise ValueError(f"eval_split={eval_split} leaves no training episode out of {len(base)}")
    return train, held_out
