"""D4RL-normalized scores of a ``lerobot-eval`` run, written to ``d4rl_score.json`` beside ``eval_info.json``.

``lerobot-eval`` writes ``eval_info.json`` with fixed keys (success rate, average return). D4RL reports
the *normalized score* ``100 * (R - R_random) / (R_expert - R_random)`` (``OfflineEnv.get_normalized_score``
in D4RL ``d4rl/offline_env.py``), with the reference returns of :mod:`lerobot_gralp.envs.d4rl_specs`.
This module reads the per-episode returns that ``lerobot-eval`` stored (``per_task[*].metrics.sum_rewards``),
normalizes them, and writes::

    {"env": "pen", "suite": "adroit", "ref_min_score": ..., "ref_max_score": ...,
     "n_episodes": N, "mean_return": ..., "normalized_score": ..., "normalized_score_std": ...,
     "per_episode": [{"episode_ix": i, "return": R, "normalized_score": s, "success": bool}, ...]}

For Kitchen the return of an episode *is* the number of subtasks it completed (D4RL's kitchen reward is 1
per subtask, once, see :class:`lerobot_gralp.envs.d4rl_envs.KitchenD4RLEnv`), so the file also has
``mean_subtasks_completed`` and, per episode, ``subtasks_completed``.

The returns must come from the D4RL reward convention, which the ``adroit`` / ``kitchen`` envs of this
package use. Usage after a plain ``lerobot-eval`` run::

    python -m lerobot_gralp.envs.scores OUTPUT_DIR --env pen
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from .d4rl_specs import D4RL_ENVS, d4rl_task

SCORE_FILE = "d4rl_score.json"
EVAL_INFO_FILE = "eval_info.json"


def normalized_score(env: str, returns: float | Sequence[float] | np.ndarray) -> np.ndarray | float:
    """``100 * (R - ref_min) / (ref_max - ref_min)`` for one return or an array of returns."""
    spec = d4rl_task(env)
    r = np.asarray(returns, dtype=np.float64)
    out = 100.0 * (r - spec.ref_min_score) / (spec.ref_max_score - spec.ref_min_score)
    return float(out) if out.ndim == 0 else out


def episodes_from_eval_info(info: dict) -> tuple[list[float], list[bool]]:
    """Per-episode returns and successes of every task in a ``lerobot-eval`` ``eval_info.json``."""
    returns: list[float] = []
    successes: list[bool] = []
    per_task = info.get("per_task")
    if not isinstance(per_task, list) or not per_task:
        raise ValueError("eval_info.json has no 'per_task' list: was it written by lerobot-eval 0.6?")
    for task in per_task:
        metrics = task.get("metrics", {})
        if "sum_rewards" not in metrics:
            raise ValueError(f"eval_info.json task {task.get('task_group')}/{task.get('task_id')} has no sum_rewards")
        rs = [float(x) for x in metrics["sum_rewards"]]
        ss = [bool(x) for x in metrics.get("successes", [False] * len(rs))]
        returns.extend(rs)
        successes.extend(ss)
    return returns, successes


def score_summary(env: str, returns: Sequence[float], successes: Sequence[bool] | None = None) -> dict:
    """The content of ``d4rl_score.json`` for ``returns`` of ``env``."""
    spec = d4rl_task(env)
    if len(returns) == 0:
        raise ValueError("no episodes to score")
    successes = list(successes) if successes is not None else [False] * len(returns)
    norm = np.asarray(normalized_score(env, returns), dtype=np.float64).reshape(-1)
    per_episode = []
    for i, (r, s, n) in enumerate(zip(returns, successes, norm, strict=True)):
        row = {"episode_ix": i, "return": float(r), "normalized_score": float(n), "success": bool(s)}
        if spec.suite == "kitchen":
            row["subtasks_completed"] = int(round(r))
        per_episode.append(row)
    out = {
        "env": env,
        "suite": spec.suite,
        "ref_min_score": spec.ref_min_score,
        "ref_max_score": spec.ref_max_score,
        "n_episodes": len(returns),
        "mean_return": float(np.mean(returns)),
        "normalized_score": float(norm.mean()),
        "normalized_score_std": float(norm.std()),
        "pc_success": float(100.0 * np.mean(successes)),
        "per_episode": per_episode,
    }
    if spec.suite == "kitchen":
        out["mean_subtasks_completed"] = float(np.mean([row["subtasks_completed"] for row in per_episode]))
    return out


def d4rl_env_of(env_type: str, task: str | None) -> str:
    """The D4RL env name of an ``--env.type`` / ``--env.task`` pair (adroit/pen -> pen, kitchen/* -> kitchen)."""
    if env_type == "kitchen":
        return "kitchen"
    if env_type == "adroit":
        if task is None:
            raise ValueError("adroit env without a task")
        d4rl_task(task)
        return task
    raise ValueError(f"no D4RL score for env type '{env_type}' (only adroit and kitchen)")


def write_score_file(output_dir: str | Path, env: str) -> dict:
    """Read ``output_dir/eval_info.json``, write ``output_dir/d4rl_score.json``, return its content."""
    output_dir = Path(output_dir)
    info_path = output_dir / EVAL_INFO_FILE
    if not info_path.is_file():
        raise FileNotFoundError(f"no {EVAL_INFO_FILE} in '{output_dir}' (run lerobot-eval with --output_dir)")
    returns, successes = episodes_from_eval_info(json.loads(info_path.read_text()))
    summary = score_summary(env, returns, successes)
    (output_dir / SCORE_FILE).write_text(json.dumps(summary, indent=2))
    return summary


def summary_line(summary: dict) -> str:
    line = (
        f"D4RL {summary['env']}: normalized score {summary['normalized_score']:.1f} "
        f"(+/- {summary['normalized_score_std']:.1f}) over {summary['n_episodes']} episodes, "
        f"mean return {summary['mean_return']:.2f}, success {summary['pc_success']:.0f}%"
    )
    if "mean_subtasks_completed" in summary:
        line += f", {summary['mean_subtasks_completed']:.2f} / 4 subtasks"
    return line


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(
        prog="python -m lerobot_gralp.envs.scores",
        description="Write d4rl_score.json (D4RL-normalized score) beside a lerobot-eval eval_info.json.",
    )
    parser.add_argument("output_dir", help="the --output_dir of a lerobot-eval run")
    parser.add_argument("--env", required=True, help=f"D4RL env: {', '.join(D4RL_ENVS)}")
    args = parser.parse_args(argv)
    try:
        summary = write_score_file(args.output_dir, args.env)
    except (FileNotFoundError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print(summary_line(summary))
    print(f"wrote {Path(args.output_dir) / SCORE_FILE}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
