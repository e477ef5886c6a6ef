#!/usr/bin/env python
"""The RoboSuite benchmark of docs/RESULTS.md: datasets, methods and one (dataset, method, seed) run each.

    python scripts/benchmark_tasks.py data lift-clean can-clean lift-mixed lift-mixed-success   # build datasets
    python scripts/benchmark_tasks.py run --data lift-clean --method act --seeds 0 1 2         # train + evaluate
    python scripts/benchmark_tasks.py list                                                      # what exists
    python scripts/benchmark_tasks.py check-rewards can-mixed     # do success flags give the stored rewards?
    python scripts/results_table.py results/bench_lift-clean --keys success chosen_step train_s

Datasets (``DATASETS``) are made by ``gralp-collect`` with fixed seeds; ``*-mixed`` merges 25 clean and 100
noisy episodes with failures kept (``lerobot-edit-dataset --operation.type merge``), ``*-mixed-success`` keeps
only the successful episodes of it (``--operation.type delete_episodes``), the filtered-imitation baseline.

A run trains with ``lerobot-train`` (the method's flags in ``METHODS``, ``--seed`` = the training seed,
``--dataset.eval_split=0.1`` for every method so that all train on the same episodes), saving
``checkpoints`` evenly spaced checkpoints (GRALP: 8, of which the 4 in stage 2 are candidates). Each candidate
is evaluated with ``lerobot-eval --env.type=robosuite`` on validation episodes (env seeds 100000 + i,
``--val-episodes``); the best one (ties: the later step) is then evaluated on test episodes (200000 + i,
``--test-episodes``). Nothing is chosen on test episodes. The record,
``results/bench_<data>/<method>__seed<k>.json``, has the command lines, git commit, machine, training seconds,
per-episode validation successes of every checkpoint, the step chosen and the per-episode test successes,
in the row format ``scripts/results_table.py`` reads. A finished record is not run again; a run interrupted
during training resumes from its last checkpoint, one interrupted after training re-uses the trained
checkpoints (delete ``--work/<data>/<method>/seed<k>``, when no run holds it, to retrain; always after a change of
the method's flags or defaults, as the folder does not record them). A method that ``continues`` a shorter one
(``act_long``: ``act`` with twice the steps) starts from that method's finished run of the same (dataset, seed)
where it kept its last checkpoint, trains only the new steps and evaluates only the new checkpoints
(``continue_from``). A run holds its folder's lock while it
works: a second ``run`` of the same (dataset, method, seed) skips it instead of sharing the folder, goes on with
the rest of its command, and then exits with an error naming the runs it skipped.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import shutil
import subprocess
import sys
import time
from dataclasses import dataclass, field, replace
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO))

from sweep import git_commit  # noqa: E402  (scripts/ is on sys.path when a script here runs)


@dataclass(frozen=True)
class Data:
    """A benchmark dataset: how it is made (``gralp-collect`` arguments, or parts merged / filtered)."""

    task: str
    collect: tuple[str, ...] = ()  # gralp-collect arguments (besides --root / --repo-id), after the collector
    merge: tuple[str, ...] = ()  # names of datasets merged into this one
    successes_of: str = ""  # the successful episodes of this dataset
    #: (dataset, floor): that dataset with the std (and half the min-max range) of its state features floored in
    #: meta/stats.json, which is what LeRobot's normalizers read: GRALP's state_std_floor for every method
    stats_floor_of: tuple[str, float] | None = None
    collector: str = "robosuite"  # gralp-collect's source: robosuite | pointmaze

    def repo_id(self, name: str) -> str:
        return f"local/{name}"


DATASETS: dict[str, Data] = {
    "lift-clean": Data("Lift", ("--task", "Lift", "--episodes", "50", "--seed", "0")),
    "can-clean": Data("PickPlaceCan", ("--task", "PickPlaceCan", "--episodes", "100", "--seed", "0")),
    "lift-clean25": Data("Lift", ("--task", "Lift", "--episodes", "25", "--seed", "1000")),
    "lift-noisy": Data("Lift", ("--task", "Lift", "--episodes", "100", "--noise", "0.5", "--keep-failures",
                                "--seed", "0")),
    "lift-mixed": Data("Lift", merge=("lift-clean25", "lift-noisy")),
    "lift-mixed-success": Data("Lift", successes_of="lift-mixed"),
    "can-clean25": Data("PickPlaceCan", ("--task", "PickPlaceCan", "--episodes", "25", "--seed", "1000")),
    "can-noisy": Data("PickPlaceCan", ("--task", "PickPlaceCan", "--episodes", "100", "--noise", "0.4",
                                       "--keep-failures", "--seed", "0")),
    "can-mixed": Data("PickPlaceCan", merge=("can-clean25", "can-noisy")),
    "can-mixed-success": Data("PickPlaceCan", successes_of="can-mixed"),
    "lift-clean-floor": Data("Lift", stats_floor_of=("lift-clean", 0.01)),
    "lift-mixed-floor": Data("Lift", stats_floor_of=("lift-mixed", 0.01)),
    "lift-mixed-success-floor": Data("Lift", stats_floor_of=("lift-mixed-success", 0.01)),
    "can-clean-floor": Data("PickPlaceCan", stats_floor_of=("can-clean", 0.01)),
    "can-mixed-floor": Data("PickPlaceCan", stats_floor_of=("can-mixed", 0.01)),
    "can-mixed-success-floor": Data("PickPlaceCan", stats_floor_of=("can-mixed-success", 0.01)),
    # flawed: every episode's first grasp attempt closes 5 cm short of the cube, then the expert retries
    "lift-flawed": Data("Lift", ("--task", "Lift", "--episodes", "50", "--early-close", "1", "--seed", "0")),
    "lift-flawed-floor": Data("Lift", stats_floor_of=("lift-flawed", 0.01)),
    "lift-varied": Data("Lift", ("--task", "Lift", "--episodes", "50", "--varied", "--seed", "0")),
    "can-varied": Data("PickPlaceCan", ("--task", "PickPlaceCan", "--episodes", "100", "--varied", "--seed", "0")),
    "lift-varied-floor": Data("Lift", stats_floor_of=("lift-varied", 0.01)),
    "can-varied-floor": Data("PickPlaceCan", stats_floor_of=("can-varied", 0.01)),
    # the varied demos' styles without their pauses (docs/RESULTS.md "PickPlaceCan and the varied demos")
    "can-varied-nopause": Data("PickPlaceCan", ("--task", "PickPlaceCan", "--episodes", "100", "--varied",
                                                "--pause-prob", "0", "--seed", "0")),
    # the stitching test (docs/RESULTS.md "Stitching"): random goal cells at most 4 moves apart, 100 x 1000 steps
    "maze-medium": Data("PointMazeMedium", ("--maze", "medium", "--episodes", "100", "--steps-per-episode", "1000",
                                            "--seed", "0"), collector="pointmaze"),
}

#: lerobot-eval's env flags per task
EVAL_ENV: dict[str, tuple[str, ...]] = {
    "Lift": ("--env.type=robosuite", "--env.task=Lift"),
    "PickPlaceCan": ("--env.type=robosuite", "--env.task=PickPlaceCan"),
    "PointMazeMedium": ("--env.type=pointmaze", "--env.maze=medium"),
}


@dataclass(frozen=True)
class Method:
    """A policy as lerobot-train trains it: its flags and its step budget per task."""

    flags: tuple[str, ...]
    steps: dict[str, int] = field(default_factory=dict)  # per task
    checkpoints: int = 4
    batch_size: int = 64
    #: share of the run before which checkpoints are not candidates (GRALP: its first half is stage 1, where the
    #: critic and planner are untrained)
    candidates_from: float = 0.0
    #: the method (same flags and checkpoint spacing, fewer steps) whose finished run of the same (dataset, seed)
    #: a run of this one continues instead of training those steps again (``continue_from``); only for methods
    #: whose training does not depend on the step budget (no learning-rate schedule over ``--steps``: ACT)
    continues: str = ""

    def train_flags(self, steps: int) -> list[str]:
        """The flags for a run of ``steps`` steps ({half} / {rest}, {two_thirds} / {third}: GRALP's stage-1 /
        stage-2 steps)."""
        return [f.format(half=steps // 2, rest=steps - steps // 2, two_thirds=2 * steps // 3,
                         third=steps - 2 * steps // 3) for f in self.flags]


#: GRALP with its defaults (the quickstart preset), half the steps per stage; stage-2 checkpoints are the candidates
GRALP = Method(("--config_path=configs/policy/gralp_quickstart.yaml", "--policy.stage1_steps={half}",
                "--policy.stage2_steps={rest}"), {"Lift": 3000, "PickPlaceCan": 5000, "PointMazeMedium": 4000},
               checkpoints=8, candidates_from=0.5)
#: GRALP before the defaults of 2026-12-18 (docs/RESULTS.md "The defaults since 2026-12-18")
GRALP_UNCAPPED = replace(GRALP, flags=(*GRALP.flags, "--policy.zforce_max_norm=null", "--policy.decode_starts=1",
                                       "--policy.n_action_steps=8"))

#: GRALP's defaults (``--policy.type=gralp``: ``planner_context=4``, not the quickstart preset's 2) with twice the
#: stage-1 steps and whole chunks, the setting chosen on the validation episodes of varied and mixed PickPlaceCan
#: in-process (docs/RESULTS.md "PickPlaceCan and the varied demos", "Mixed PickPlaceCan"): 5000 + 2500 steps on
#: PickPlaceCan, the 4 checkpoints after stage 1 the candidates. ``reward_from=success`` derives
#: the same rewards from the episodes' success flags and ends (every benchmark dataset stores exactly those,
#: which ``check_rewards_derivable`` verifies before training) and so loads no ``next.reward`` window: a quarter
#: less loading per sample (docs/RESULTS.md "Where LeRobotDataset's loading time goes"), the same model.
GRALP_S1LONG_N8 = Method(("--policy.type=gralp", "--policy.stage1_steps={two_thirds}",
                          "--policy.stage2_steps={third}", "--policy.n_action_steps=8",
                          "--policy.reward_from=success"),
                         {"PickPlaceCan": 7500}, checkpoints=12, candidates_from=2 / 3)

#: LeRobot's ACT, CPU-sized (below)
ACT = Method(("--policy.type=act", "--policy.chunk_size=20", "--policy.n_action_steps=10",
              "--policy.dim_model=256", "--policy.dim_feedforward=1024", "--policy.n_encoder_layers=2",
              "--policy.optimizer_lr=1e-4", "--policy.optimizer_lr_backbone=1e-4"),
             {"Lift": 2000, "PickPlaceCan": 3200, "PointMazeMedium": 2700})

#: CPU-sized LeRobot baselines (their defaults are sized for a GPU: ACT 100-step chunks; diffusion 249M parameters
#: and 100 DDPM steps). Step budgets give each at least the training wall-clock of GRALP's lerobot-train run on
#: the same task on this machine (measured: docs/RESULTS.md "Benchmark").
METHODS: dict[str, Method] = {
    "gralp": GRALP,
    # GRALP as it was before the defaults of 2026-12-18 (Z-force unbounded, one decode start, whole chunks):
    # the benchmark's GRALP rows made before then
    "gralp_uncapped": GRALP_UNCAPPED,
    # GRALP as it was before state_std_floor too (plain standardization): the benchmark's first GRALP row
    "gralp_floor0": replace(GRALP_UNCAPPED, flags=(*GRALP_UNCAPPED.flags, "--policy.state_std_floor=0")),
    # Table 2's ablations (docs/method.md "Table 2 ablations")
    "gralp_no_cql": replace(GRALP, flags=(*GRALP.flags, "--policy.use_cql=false")),
    "gralp_critic_ignore": replace(GRALP, flags=(*GRALP.flags, "--policy.use_cem=false")),
    "gralp_h1": replace(GRALP, flags=(*GRALP.flags, "--policy.horizon=1")),
    # the stitching preset configs/policy/gralp_pointmaze.yaml (the quickstart's with V's expectile at 0.9;
    # docs/method.md "Expectile"), as a user runs it: --config_path, the steps of each stage from its budget
    "gralp_pointmaze": replace(GRALP, flags=("--config_path=configs/policy/gralp_pointmaze.yaml",
                                             *GRALP.flags[1:]), steps={"PointMazeMedium": 4000}),
    "gralp_s1long_n8": GRALP_S1LONG_N8,
    "act": ACT,
    # ACT with twice the steps on PickPlaceCan, where it chose its last checkpoint (still improving): the same run
    # continued from act's when that kept its last checkpoint, its candidates every 800 steps as act's
    "act_long": replace(ACT, steps={"PickPlaceCan": 6400}, checkpoints=8, continues="act"),
    "diffusion": Method(("--policy.type=diffusion", "--policy.horizon=16", "--policy.n_action_steps=8",
                         "--policy.down_dims=[64,128,256]", "--policy.noise_scheduler_type=DDIM",
                         "--policy.num_inference_steps=10"),
                        {"Lift": 3000, "PickPlaceCan": 5000, "PointMazeMedium": 4000}),
}

ENV = {"MUJOCO_GL": os.environ.get("MUJOCO_GL", "egl"), "HF_HUB_OFFLINE": "1", "HF_DATASETS_OFFLINE": "1",
       "WANDB_MODE": "disabled", "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}


def sh(cmd: list[str], log: Path | None = None) -> float:
    """Run ``cmd`` (output to ``log`` when given); returns its wall-clock seconds; raises on failure."""
    start = time.perf_counter()
    env = {**os.environ, **ENV}
    if log is None:
        subprocess.run(cmd, check=True, env=env, cwd=REPO)
    else:
        log.parent.mkdir(parents=True, exist_ok=True)
        with open(log, "w") as out:
            proc = subprocess.run(cmd, stdout=out, stderr=subprocess.STDOUT, env=env, cwd=REPO)
        if proc.returncode:
            tail = log.read_text(errors="replace")[-3000:]
            raise SystemExit(f"{' '.join(cmd[:2])} failed (exit {proc.returncode}), log {log}:\n{tail}")
    return time.perf_counter() - start


def data_root(args, name: str) -> Path:
    return Path(args.data_dir) / name


def build_data(args, name: str) -> Path:
    """Make dataset ``name`` (and what it is made from) unless it exists."""
    spec, root = DATASETS[name], data_root(args, name)
    if (root / "meta" / "info.json").exists():
        return root
    if spec.collect:
        sh([str(BIN / "gralp-collect"), spec.collector, *spec.collect, "--root", str(root), "--repo-id",
            spec.repo_id(name)])
    elif spec.merge:
        parts = [build_data(args, p) for p in spec.merge]
        sh([str(BIN / "lerobot-edit-dataset"), "--new_repo_id", spec.repo_id(name), "--new_root", str(root),
            "--operation.type", "merge", "--operation.repo_ids", str([DATASETS[p].repo_id(p) for p in spec.merge]),
            "--operation.roots", str([str(p) for p in parts])])
    elif spec.stats_floor_of:
        source, floor = spec.stats_floor_of
        floor_stats(build_data(args, source), root, floor)
        print(f"{name}: {source} with its state stats floored at {floor}")
    else:
        source = build_data(args, spec.successes_of)
        failed = failed_episodes(source)
        sh([str(BIN / "lerobot-edit-dataset"), "--repo_id", DATASETS[spec.successes_of].repo_id(spec.successes_of),
            "--root", str(source), "--new_repo_id", spec.repo_id(name), "--new_root", str(root),
            "--operation.type", "delete_episodes", "--operation.episode_indices", str(failed)])
        print(f"{name}: {spec.successes_of} without its {len(failed)} failed episodes {failed}")
    return root


#: the state features every benchmark method reads (concatenated in this order by BC), whose stats get floored
STATE_KEYS = ("observation.state", "observation.environment_state")


def floor_stats(source: Path, root: Path, floor: float) -> None:
    """Copy the dataset at ``source`` to ``root`` with, for each state feature, std >= ``floor`` and min / max
    widened about their midpoint to a range >= 2 ``floor`` (MEAN_STD then divides by at most 1 / ``floor``, and
    so does MIN_MAX, which divides by half the range). Written to a temporary folder, then renamed."""
    import numpy as np

    tmp = root.with_name(root.name + ".tmp")
    shutil.rmtree(tmp, ignore_errors=True)
    shutil.copytree(source, tmp)
    stats_path = tmp / "meta" / "stats.json"
    stats = json.loads(stats_path.read_text())
    for key in STATE_KEYS:
        if key in stats:
            entry = stats[key]
            entry["std"] = np.maximum(entry["std"], floor).tolist()
            lo, hi = np.asarray(entry["min"]), np.asarray(entry["max"])
            mid, half = (lo + hi) / 2, np.maximum((hi - lo) / 2, floor)
            entry["min"], entry["max"] = (mid - half).tolist(), (mid + half).tolist()
    stats_path.write_text(json.dumps(stats, indent=4))
    tmp.rename(root)


def read_frames(root: Path, columns: list[str]):
    """The ``columns`` of every frame of the LeRobotDataset at ``root`` (its ``data/`` parquet files), a DataFrame."""
    import pandas as pd

    files = sorted((root / "data").rglob("*.parquet"))
    if not files:
        raise SystemExit(f"error: {root / 'data'} holds no parquet files")
    return pd.concat([pd.read_parquet(f, columns=columns) for f in files])


def failed_episodes(root: Path) -> list[int]:
    """Episodes of the dataset at ``root`` in which ``next.success`` is never true."""
    frames = read_frames(root, ["episode_index", "next.success"])
    succeeded = frames.groupby("episode_index")["next.success"].any()
    return [int(ep) for ep, ok in succeeded.items() if not ok]


#: lerobot-eval itself (its ``main``: plugins, env, policy, processors, ``eval_policy_all``, eval_info.json), with
#: the rendering of the first 10 episodes to mp4 turned off: that rendering triples the time of a RoboSuite
#: evaluation on this CPU (measured: 45 s vs 15 s for 5 Lift episodes) and changes no success. It also writes
#: each episode's length (steps to its end: to success, where the env terminates on success) beside
#: eval_info.json as episode_lengths.json, read from the ``done`` flags of LeRobot's own ``rollout``.
LEROBOT_EVAL_NO_VIDEO = """
import json, pathlib, sys
import lerobot.scripts.lerobot_eval as le
render, roll, lengths = le.eval_policy_all, le.rollout, []
def eval_policy_all(*args, **kwargs):
    return render(*args, **{**kwargs, "max_episodes_rendered": 0, "videos_dir": None})
def rollout(*args, **kwargs):
    out = roll(*args, **kwargs)
    done = out["done"].bool()
    lengths.extend(int(d.int().argmax()) + 1 if d.any() else len(d) for d in done)
    return out
le.eval_policy_all, le.rollout = eval_policy_all, rollout
sys.argv[0] = "lerobot-eval"
le.main()
out = next(a.split("=", 1)[1] for a in sys.argv if a.startswith("--output_dir="))
pathlib.Path(out, "episode_lengths.json").write_text(json.dumps(lengths))
"""


def evaluate(args, ckpt: Path, task: str, first_seed: int, episodes: int, out: Path, videos: bool = False) -> dict:
    """``lerobot-eval`` of ``ckpt`` on ``episodes`` episodes seeded ``first_seed + i``: per-episode successes
    (with ``videos``, the plain lerobot-eval CLI, which also renders the first 10 episodes)."""
    info_path = out / "eval_info.json"
    if not info_path.exists():
        if out.exists():
            shutil.rmtree(out)
        out.mkdir(parents=True)  # lerobot-eval makes it only when it writes videos
        cli = [str(BIN / "lerobot-eval")] if videos else [sys.executable, "-c", LEROBOT_EVAL_NO_VIDEO]
        seconds = sh([*cli, f"--policy.path={ckpt}", *EVAL_ENV[task],
                      f"--eval.n_episodes={episodes}", f"--eval.batch_size={args.eval_batch}",
                      "--eval.use_async_envs=false", f"--seed={first_seed}", f"--output_dir={out}"],
                     log=out.parent / f"{out.name}.log")
        (out / "seconds").write_text(f"{seconds:.1f}")
    info = json.loads(info_path.read_text())
    successes = [int(s) for s in info["per_task"][0]["metrics"]["successes"]]  # the one task's episodes
    seconds = float((out / "seconds").read_text()) if (out / "seconds").exists() else float("nan")
    result = {"successes": successes, "success": sum(successes) / len(successes), "eval_s": seconds,
              "seeds": [first_seed, first_seed + episodes - 1]}
    lengths_path = out / "episode_lengths.json"
    if lengths_path.exists():  # lerobot-eval's episodes in order, the batches' padding episodes dropped
        lengths = json.loads(lengths_path.read_text())[: len(successes)]
        reached = [n for n, ok in zip(lengths, successes, strict=True) if ok]
        result.update(episode_lengths=lengths, steps_to_goal=sum(reached) / len(reached) if reached else None)
    return result


def machine() -> str:
    cores = os.cpu_count()
    try:
        import torch

        gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    except ImportError:
        gpu = "?"
    return f"{platform.machine()} {cores} cores, {gpu}, OMP_NUM_THREADS={ENV['OMP_NUM_THREADS']}"


def write_record(path: Path, script: str, data: str, row: dict, **extra) -> None:
    """Write one run's record (the row format ``scripts/results_table.py`` reads) to ``path`` atomically: the
    command line of ``script``, the dataset, git commit, machine, ``extra`` fields and the row."""
    spec = DATASETS[data]
    record = {"command": f"scripts/{script} " + " ".join(sys.argv[1:]), "data": data, "repo_id": spec.repo_id(data),
              "task": spec.task, "git": git_commit(), "machine": machine(), **extra, "rows": [row]}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(record, indent=1))
    tmp.rename(path)


def candidates(saved: list[int], method: Method, steps: int) -> list[int]:
    """The saved checkpoint steps a run chooses among: those after ``method.candidates_from`` of its steps."""
    return sorted(step for step in saved if step > method.candidates_from * steps)


def choose(validation: dict[int, dict]) -> int:
    """The checkpoint with the highest validation success; a tie goes to the later step."""
    return max(validation, key=lambda step: (validation[step]["success"], step))


#: the lerobot-train flags that set a run's budget and checkpoint spacing: all a continued run changes
BUDGET_FLAGS = ("--steps=", "--save_freq=")


def last_step_file(train_dir: Path) -> Path:
    """The file lerobot-train writes with the step of its last checkpoint in the run folder ``train_dir``."""
    return train_dir / "checkpoints" / "last" / "training_state" / "training_step.json"


def train(train_cmd: list[str], work: Path) -> float:
    """Train with ``train_cmd`` into ``work/train`` unless done; the training's wall-clock seconds.

    A run interrupted mid-training (a session's end kills it) resumes from its last checkpoint
    (``lerobot-train --resume=true``, which restores the weights, optimizer, scheduler and step). Its seconds are
    the sum of its pieces, each counted up to the last checkpoint it wrote: the steps redone after that are not
    counted twice. ``work/train_seconds`` marks a finished training; ``work/train_pieces`` holds the seconds of
    the interrupted pieces, ``work/train_started`` the start time of the piece under way (a piece whose start
    was not recorded counts as unknown, NaN, and so does the total). Checkpoints are never deleted here: only a
    run that wrote none starts again from scratch.
    """
    done, pieces, started = work / "train_seconds", work / "train_pieces", work / "train_started"
    if done.exists():
        return float(done.read_text())
    last = work / "train" / "checkpoints" / "last"
    last_step = last_step_file(work / "train")
    earlier: list[float] = []
    if last_step.exists():  # interrupted after a checkpoint: count the piece up to it, then resume from it
        earlier = [float(x) for x in pieces.read_text().split()] if pieces.exists() else []
        written = last_step.stat().st_mtime
        if started.exists():
            earlier.append(max(0.0, written - float(started.read_text())))
        else:
            print(f"warning: {work} has no record of when its interrupted training started: its seconds are unknown",
                  flush=True)
            earlier.append(float("nan"))
        # The budget and spacing of this run, over the checkpoint's own (the same, unless it continues a shorter
        # run: ``continue_from``); lerobot-train's CLI flags override a resumed config.
        budget = [flag for flag in train_cmd if flag.startswith(BUDGET_FLAGS)]
        cmd = [train_cmd[0], "--resume=true", f"--config_path={last / 'pretrained_model' / 'train_config.json'}",
               *budget, f"--output_dir={work / 'train'}"]
        print(f"resuming {work / 'train'} from its last checkpoint ({last.resolve().name})", flush=True)
    else:
        if (work / "train").exists():  # an attempt killed before its first checkpoint
            shutil.rmtree(work / "train")
        cmd = train_cmd
    work.mkdir(parents=True, exist_ok=True)
    pieces.write_text(" ".join(f"{x:.1f}" for x in earlier))
    started.write_text(f"{time.time():.1f}")
    seconds = sum(earlier) + sh(cmd, log=work / f"train{'.resume' + str(len(earlier)) if earlier else ''}.log")
    done.write_text(f"{seconds:.1f}")
    started.unlink()
    return seconds


def continue_from(args, data: str, method: Method, seed: int, work: Path, train_cmd: list[str], steps: int) -> None:
    """Start ``work`` from the finished run of ``method.continues`` on the same (dataset, seed), if it can be
    continued (``why_not_continued``), writing ``work/train/continued.json`` (the shorter run's record, seconds
    and validation results); otherwise leave ``work`` to train from scratch.

    The shorter run's training folder is copied (whole, then renamed into place) and ``train`` resumes it to
    ``steps`` with lerobot-train's sample-exact resume: for a method whose training does not depend on
    ``--steps`` (no learning-rate schedule over the run) that is the longer run, up to the random draws after
    the resume (a resumed run's dropout and noise are drawn afresh, as in any resumed run). Its seconds count as
    this run's first piece, and the validation results of its checkpoints are taken over (those it did not keep
    are gone; the one it kept is copied), so only the new checkpoints are evaluated.
    """
    record = Path(args.results) / f"bench_{data}" / f"{method.continues}__seed{seed}.json"
    base_work = Path(args.work) / data / method.continues / f"seed{seed}"
    partial = work / "train.partial"
    shutil.rmtree(partial, ignore_errors=True)  # a copy killed midway
    with work_lock(base_work):  # a run of the shorter method would otherwise delete checkpoints mid-copy
        why = why_not_continued(args, data, method, train_cmd, steps, record, base_work)
        if why:
            print(f"{work}: not continuing {method.continues} ({why}): training from scratch", flush=True)
            return
        row = json.loads(record.read_text())["rows"][0]
        work.mkdir(parents=True, exist_ok=True)
        shutil.copytree(base_work / "train", partial, symlinks=True)  # ``last`` is a relative link
    continued = {"record": str(record), "train_s": row["train_s"], "validation": row["validation"]}
    # inside the copied folder, so that it is there exactly when the copy is (lerobot-train ignores the file)
    (partial / "continued.json").write_text(json.dumps(continued, indent=1))
    (work / "train_pieces").write_text(f"{row['train_s']:.1f}")
    # ``train`` counts a piece from train_started to the last checkpoint's mtime: 0 s for the copied one
    (work / "train_started").write_text(f"{last_step_file(partial).stat().st_mtime:.1f}")
    partial.rename(work / "train")
    print(f"{work}: continuing {base_work} from its last step ({record})", flush=True)


def why_not_continued(args, data: str, method: Method, train_cmd: list[str], steps: int, record: Path,
                      base_work: Path) -> str:
    """Why the finished run of ``method.continues`` (record ``record``, folder ``base_work``) cannot be continued
    into a run of ``method`` with ``train_cmd`` and ``steps``; ``""`` when it can: the same flags (its recorded
    command but for the budget and the folder), ``steps`` more with its checkpoint spacing, its last checkpoint
    kept (a run keeps the one it chose, unless ``--keep-checkpoints``), and its checkpoints validated on the
    episodes this run validates on."""
    from lerobot_gralp import protocol

    base = METHODS[method.continues]
    base_steps = base.steps[DATASETS[data].task]
    if (base.flags != method.flags or steps <= base_steps
            or base_steps // base.checkpoints != steps // method.checkpoints):
        return f"its flags, checkpoint spacing or steps ({steps}) do not extend {method.continues}'s ({base_steps})"
    if not record.exists():
        return f"{record} does not exist"
    saved = json.loads(record.read_text())

    def without_budget(cmd: list[str]) -> list[str]:
        return [flag for flag in cmd if not flag.startswith((*BUDGET_FLAGS, "--output_dir="))]

    if without_budget(saved.get("train_command", "").split()) != without_budget(train_cmd[1:]):
        return f"{record} was trained with other flags ({saved.get('train_command', 'not recorded')})"
    last_step = last_step_file(base_work / "train")
    if not last_step.exists() or json.loads(last_step.read_text())["step"] != base_steps:
        return f"{base_work} has no checkpoint at its last step {base_steps} (a run keeps the one it chose only)"
    seeds = [protocol.VALIDATION_SEED, protocol.VALIDATION_SEED + args.val_episodes - 1]
    if any(result.get("seeds") != seeds for result in saved["rows"][0]["validation"].values()):
        return f"its checkpoints were validated on other episodes than env seeds {seeds[0]}-{seeds[1]}"
    return ""


class WorkInUse(SystemExit):
    """A (dataset, method, seed) work folder another ``run`` holds: ``main`` skips that run and goes on."""


@contextlib.contextmanager
def work_lock(work: Path):
    """Hold the lock of ``work`` for one run (``.seed<k>.lock`` beside it, the dataset writer's ``flock``): two
    ``run`` commands on one folder would resume, evaluate and delete each other's checkpoints. The lock goes with
    its process, so a killed run leaves no stale lock."""
    from lerobot_gralp.data.writer import TargetExistsError, target_lock

    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(target_lock(work))
        except TargetExistsError:
            raise WorkInUse(f"error: {work} is in use by another `benchmark_tasks.py run` (it holds "
                             f"{work.parent / f'.{work.name}.lock'}); wait for it to finish or stop it, then run "
                             "this again") from None
        yield


def check_budget(data: str, method_name: str, steps: int | None) -> None:
    """A method defined for some tasks only (``gralp_s1long_n8``) is refused on the others, unless ``--steps``.
    ``main`` checks every (data, method) pair of a ``run`` command before its first run."""
    task, budgets = DATASETS[data].task, METHODS[method_name].steps
    if task not in budgets and steps is None:
        raise SystemExit(f"error: method {method_name} has no step budget for {task} (dataset {data}); it is "
                         f"defined for {', '.join(sorted(budgets))} (or give --steps)")


def check_rewards_derivable(root: Path) -> None:
    """Refuse a dataset whose stored rewards ``--policy.reward_from=success`` would not reproduce.

    That mode gives reward 1 (and a terminal) on the last frame of each episode with a ``next.success`` frame
    and 0 everywhere else. A method using it must train on what the dataset stores, so every episode must have
    ``next.success`` on no frame but its last (then "an episode with a success frame" and "one whose last frame
    succeeds" are the same), ``next.reward`` exactly 1 there and 0 elsewhere, and ``next.done`` on its last frame
    exactly when it succeeded and on no earlier one.
    """
    import numpy as np

    frames = read_frames(root, ["episode_index", "frame_index", "next.reward", "next.done", "next.success"])
    for episode, frame in frames.sort_values(["episode_index", "frame_index"]).groupby("episode_index"):
        reward, done, success = (frame[k].to_numpy() for k in ("next.reward", "next.done", "next.success"))
        expected = np.zeros(len(reward))
        expected[-1] = float(success[-1])
        problems = []
        if not np.array_equal(reward, expected):
            wrong = np.flatnonzero(reward != expected)
            problems.append("next.reward " + ", ".join(f"{reward[i]:g} on frame {i} (expected {expected[i]:g})"
                                                       for i in wrong[:5]) + (" ..." if len(wrong) > 5 else ""))
        if success[:-1].any():
            problems.append(f"next.success on frame {int(np.argmax(success[:-1]))} before the last")
        if done[:-1].any():
            problems.append(f"next.done on frame {int(np.argmax(done[:-1]))} before the last")
        if bool(done[-1]) != bool(success[-1]):
            problems.append(f"the last frame has next.done {bool(done[-1])} but next.success {bool(success[-1])}")
        if problems:
            raise SystemExit(f"error: {root}: episode {episode}: --policy.reward_from=success would not reproduce "
                             f"the stored rewards: {'; '.join(problems)}")


def train_command(data: str, method: Method, seed: int, steps: int, root: Path, work: Path) -> list[str]:
    """The lerobot-train command of a run: ``steps`` steps, ``method.checkpoints`` checkpoints, into ``work/train``."""
    from lerobot_gralp import protocol

    return [str(BIN / "lerobot-train"), f"--dataset.repo_id={DATASETS[data].repo_id(data)}", f"--dataset.root={root}",
            f"--dataset.eval_split={protocol.EVAL_SPLIT}", *method.train_flags(steps),
            f"--steps={steps}", f"--save_freq={steps // method.checkpoints}", f"--batch_size={method.batch_size}",
            "--num_workers=1", f"--seed={seed}", "--policy.device=cpu", "--policy.push_to_hub=false",
            "--wandb.enable=false", "--log_freq=100", f"--output_dir={work / 'train'}"]


def run_one(args, data: str, method_name: str, seed: int) -> Path:
    from lerobot_gralp import protocol

    spec, method = DATASETS[data], METHODS[method_name]
    record_path = Path(args.results) / f"bench_{data}" / f"{method_name}__seed{seed}.json"
    if record_path.exists():
        print(f"{record_path} exists: skipped")
        return record_path
    work = Path(args.work) / data / method_name / f"seed{seed}"
    with work_lock(work):  # held from building the data to the record
        if record_path.exists():  # written by a run that held the lock before this one
            print(f"{record_path} exists: skipped")
            return record_path
        root = build_data(args, data)
        if "--policy.reward_from=success" in method.flags:
            check_rewards_derivable(root)
        steps = method.steps[spec.task] if args.steps is None else args.steps
        train_cmd = train_command(data, method, seed, steps, root, work)
        if not (work / "train_seconds").exists():
            print(f"[{data} {method_name} seed {seed}] training {steps} steps -> {work / 'train'}", flush=True)
        if method.continues and not (work / "train").exists():
            continue_from(args, data, method, seed, work, train_cmd, steps)
        continued_file = work / "train" / "continued.json"  # there from the copy on, also after a kill
        continued = json.loads(continued_file.read_text()) if continued_file.exists() else {}
        train_s = train(train_cmd, work)
        saved = {int(p.name): p / "pretrained_model" for p in (work / "train" / "checkpoints").iterdir()
                 if p.name.isdigit()}
        taken_over = {int(step): result for step, result in continued.get("validation", {}).items()}
        taken_over = {step: taken_over[step] for step in candidates(list(taken_over), method, steps)}
        ckpts = [(step, saved[step]) for step in candidates(list(saved), method, steps)]
        validation = dict(taken_over)
        for step, ckpt in ckpts:
            if step not in taken_over:
                validation[step] = evaluate(args, ckpt, spec.task, protocol.VALIDATION_SEED, args.val_episodes,
                                            work / f"val_{step}")
            print(f"[{data} {method_name} seed {seed}] step {step}: validation {validation[step]['success']:.2f}"
                  + (" (taken over)" if step in taken_over else ""), flush=True)
        chosen = choose(validation)
        if chosen not in saved:  # the shorter run kept the checkpoint it chose, which beats its others
            raise RuntimeError(f"{work}: checkpoint {chosen} was chosen but is not saved (saved: {sorted(saved)})")
        test = evaluate(args, saved[chosen], spec.task, protocol.TEST_SEED, args.test_episodes, work / "test",
                        videos=args.videos)
        print(f"[{data} {method_name} seed {seed}] step {chosen} chosen: test {test['success']:.2f}", flush=True)
        row = {"variant": method_name, "seed": seed, "steps": steps, "train_s": train_s, "chosen_step": float(chosen),
               "validation": {str(s): v for s, v in validation.items()},
               "validation_success": validation[chosen]["success"],
               "success": test["success"], "successes": test["successes"], "eval_split": "test",
               "eval_seeds": test["seeds"], "eval_s": test["eval_s"]}
        if continued:
            row.update(continued_from=continued["record"], validation_taken_over=sorted(taken_over))
        if "steps_to_goal" in test:
            row.update(steps_to_goal=test["steps_to_goal"], episode_lengths=test["episode_lengths"])
        write_record(record_path, "benchmark_tasks.py", data, row, train_command=" ".join(train_cmd[1:]))
        print(f"wrote {record_path}", flush=True)
        if not args.keep_checkpoints:  # keep the chosen one only
            for ckpt in (work / "train" / "checkpoints").iterdir():
                if ckpt.name.isdigit() and int(ckpt.name) != chosen:
                    shutil.rmtree(ckpt, ignore_errors=True)
        return record_path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data-dir", default=str(REPO / "runs" / "bench_data"))
    parser.add_argument("--work", default=str(REPO / "runs" / "bench"))
    parser.add_argument("--results", default=str(REPO / "results"))
    sub = parser.add_subparsers(dest="cmd", required=True)
    p_data = sub.add_parser("data", help="build datasets")
    p_data.add_argument("names", nargs="+", choices=sorted(DATASETS))
    p_run = sub.add_parser("run", help="train and evaluate (dataset, method, seed) runs")
    p_run.add_argument("--data", nargs="+", required=True, choices=sorted(DATASETS))
    p_run.add_argument("--method", nargs="+", required=True, choices=sorted(METHODS))
    p_run.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    p_run.add_argument("--steps", type=int, default=None, help="override the method's step budget")
    p_run.add_argument("--val-episodes", type=int, default=20)
    p_run.add_argument("--test-episodes", type=int, default=50)
    p_run.add_argument("--eval-batch", type=int, default=5)
    p_run.add_argument("--keep-checkpoints", action="store_true")
    p_run.add_argument("--videos", action="store_true", help="render the test run's first 10 episodes (slower)")
    sub.add_parser("list", help="datasets and methods")
    p_check = sub.add_parser("check-rewards", help="check that --policy.reward_from=success reproduces the stored "
                                                   "rewards of built datasets (run does it before such a method)")
    p_check.add_argument("names", nargs="+", choices=sorted(DATASETS))
    args = parser.parse_args()
    git_commit()  # the code this run starts from, before anything can change it
    if args.cmd == "list":
        for name, spec in DATASETS.items():
            print(f"{name:20s} {spec.task:13s} {'built' if (data_root(args, name) / 'meta').exists() else '-'}")
        for name, method in METHODS.items():
            print(f"{name:20s} {method.steps} {' '.join(method.flags)}")
    elif args.cmd == "check-rewards":
        for name in args.names:
            check_rewards_derivable(data_root(args, name))
            print(f"{name}: --policy.reward_from=success gives the stored rewards of every episode")
    elif args.cmd == "data":
        for name in args.names:
            print(f"{name}: {build_data(args, name)}")
    else:
        for data in args.data:  # every pair before the first run, not hours into the command
            for method in args.method:
                check_budget(data, method, args.steps)
        in_use = []
        for seed in args.seeds:
            for data in args.data:
                for method in args.method:
                    try:
                        run_one(args, data, method, seed)
                    except WorkInUse:  # another command runs this one: go on with the rest
                        print(f"[{data} {method} seed {seed}] skipped: its work folder (or the one it continues) is "
                              "in use by another run",
                              flush=True)
                        in_use.append(f"{data} {method} seed {seed}")
        if in_use:
            raise SystemExit(f"error: not run, their work folders are held by another `benchmark_tasks.py run`: "
                             f"{', '.join(in_use)}; run this again once it has finished")


if __name__ == "__main__":
    main()
