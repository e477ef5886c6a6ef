#!/usr/bin/env python
"""Compare GRALP variants side by side on one dataset: same data, training seeds, steps and eval episodes.

    python scripts/sweep.py --repo-id local/lift --root DATA --task Lift \\
        --variant base='{}' --variant hinge='{"cql_estimator": "hinge"}' \\
        --stage1 1500 --stage2 1500 --seeds 0 1 2 --eval-episodes 20 --results results/lift_critic

Each variant trains both stages in this process from in-memory windows (``lerobot_gralp.windows``: the same
windows as LeRobotDataset, ~10x faster to draw on a CPU; ``lerobot-train`` itself is not used), once per
training seed (``--seeds``: model initialisation, data order and the per-step noise). The evaluation protocol
(``lerobot_gralp.protocol``, ``docs/method.md``) is built in:

* the dataset is split by episode with LeRobot's rule (``--eval-split``, as ``lerobot-train
  --dataset.eval_split``): training windows come from the training episodes only, and the health report of
  ``gralp-diagnose`` (``lerobot_gralp.diagnostics.health_report``) is computed on the held-out episodes;
* with ``--eval-episodes > 0`` each model is rolled out in lerobot-eval's env for ``--task`` (``RobosuiteGymEnv``, or
  ``PointMazeGoalEnv`` for ``PointMazeMedium``): ``--split validation`` (the
  default: for choosing anything) uses env seeds 100000, 100001, ...; ``--split test`` (for reporting, with
  every setting frozen) uses 200000, 200001, .... Env and torch are seeded per episode, so a row does not
  depend on the rows before it, and ``--load`` repeats it.

Variant values are JSON dicts of GralpConfig overrides on top of ``--base`` (also JSON). ``--acting``
overrides change only how a trained model acts (CEM, ``decode_starts``), so they share its training.
Variants that differ only in fields stage 1 never reads (``configuration_gralp.STAGE2_FIELDS``: critics,
planner, CEM) share one trained CDAE per seed: stage 1 runs once, and each such variant starts stage 2 from
the same CDAE weights, data-order state and noise seed (a variant with the critic and planner architecture of
the first is then bitwise the model a run from scratch would give).

With ``--results DIR`` each finished (variant, seed) run is written at once to ``DIR/<variant>__seed<k>.json``
(its config overrides, the health report, the success rate, timings, thread count, git commit; the command
line that wrote it, ``--root`` as given and the whole dataset's frame and episode counts, held-out episodes
included), and a later run of the same command skips the runs whose file exists, so an interrupted sweep
continues (its new files then carry the resuming command line). With ``--save DIR`` a run holds the lock of
its model folder (``DIR/<variant>/.seed<k>.lock``) from before its training to its record, so a second sweep
on the same (variant, seed) skips it, goes on with its other runs and then exits with an error naming it;
a model is swapped into its folder only once complete (``save_run``). The table at
the end shows every run and, for variants with several seeds, mean +- std over seeds.

Runs are bitwise reproducible for a given torch thread count (``OMP_NUM_THREADS``; each row records
``threads``). Another thread count reorders floating-point sums, and two otherwise identical runs drift
apart within a few hundred steps, which moves the success rate about as much as another seed would.
"""

from __future__ import annotations

import argparse
import contextlib
import copy
import functools
import json
import os
import shlex
import shutil
import subprocess
import sys
import time
from dataclasses import asdict, replace
from pathlib import Path

import numpy as np
import torch

GROUPS = ("cdae", "critic", "planner")
#: GralpConfig fields every row records with their resolved values, so a table stays readable when defaults change.
RECORDED_FIELDS = ("horizon", "planner_context", "cql_estimator", "cql_alpha", "cql_temperature", "use_cql",
                   "value_target", "expectile", "target_update_tau", "grad_clip_norm", "awr_temperature",
                   "use_cem", "decode_starts", "planner_components", "n_action_steps",
                   "use_zforce", "use_state_dropout", "state_std_floor", "zforce_max_norm")


def group_grad_norms(policy) -> dict[str, float]:
    """The gradient norm of each parameter group of ``get_optim_params`` (CDAE, critic, planner + proposal)."""
    out = {}
    for name, group in zip(GROUPS, policy.get_optim_params(), strict=True):
        grads = [p.grad.norm() for p in group["params"] if p.grad is not None]
        if grads:
            out[f"grad_norm_{name}"] = float(torch.stack(grads).norm())
    return out


def train(name: str, policy, pre, windows, args, data_gen: torch.Generator, steps: range) -> tuple[dict, float]:
    """Training steps ``steps`` as lerobot-train runs them (forward, backward, LeRobot's global clip if the preset
    asks for one, the preset's optimizer step, update()); returns the mean of each logged value over the last
    ``--log-every`` steps and the seconds taken."""
    preset = optimizer_preset(policy.config, args)
    optimizer = preset.build(policy.get_optim_params())
    start = time.perf_counter()
    policy.train()
    recent: dict[str, list[float]] = {}
    for step in steps:
        loss, info = policy.forward(pre(windows.sample(args.batch_size, data_gen)))
        optimizer.zero_grad()
        loss.backward()
        info.update(group_grad_norms(policy))
        if preset.grad_clip_norm > 0:
            torch.nn.utils.clip_grad_norm_(policy.parameters(), preset.grad_clip_norm)
        optimizer.step()
        policy.update()
        for key, value in info.items():
            recent.setdefault(key, []).append(float(value))
        if args.log_every and (step + 1) % args.log_every == 0:
            shown = {k: round(float(np.mean(v)), 3) for k, v in recent.items() if k in args.log_keys}
            print(f"[{name}] step {step + 1} {time.perf_counter() - start:.0f}s {shown}", flush=True)
            if step + 1 < steps.stop:
                recent = {}
    return {k: float(np.mean(v)) for k, v in recent.items()}, time.perf_counter() - start


def optimizer_preset(cfg, args):
    """GRALP's preset (per-group clip), or with ``--global-clip`` LeRobot's clip over all parameters at once,
    as GRALP trained before lerobot_gralp/optim.py (to reproduce those runs)."""
    preset = cfg.get_optimizer_preset()
    if args.global_clip:
        preset = replace(preset, grad_clip_norm=cfg.grad_clip_norm, group_clip_norm=0.0)
    return preset


class Stage1Cache:
    """One trained CDAE per (seed, stage-1 config): what stage 2 of every variant that shares them starts from.

    With a ``folder`` (``--stage1-cache``) the entries are also written there (one ``.pt`` per key, named by
    its hash), so later sweeps on the same data and stage-1 settings skip stage 1 too."""

    def __init__(self, folder: str | None = None, data_id: str = ""):
        self.entries: dict[str, dict] = {}
        self.folder = Path(folder) if folder else None
        self.data_id = data_id

    def _file(self, key: str) -> Path | None:
        if self.folder is None:
            return None
        import hashlib

        return self.folder / f"stage1_{hashlib.sha1((self.data_id + key).encode()).hexdigest()[:16]}.pt"

    def _lookup(self, key: str) -> dict | None:
        if key not in self.entries and (path := self._file(key)) is not None and path.exists():
            self.entries[key] = torch.load(path, weights_only=False)
        return self.entries.get(key)

    def _store(self, key: str, entry: dict) -> None:
        self.entries[key] = entry
        if (path := self._file(key)) is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            torch.save(entry, path.with_suffix(".tmp"))
            path.with_suffix(".tmp").rename(path)

    @staticmethod
    def key(cfg, seed: int) -> str:
        from lerobot_gralp.configuration_gralp import STAGE2_FIELDS

        fields = {k: v for k, v in asdict(cfg).items() if k not in STAGE2_FIELDS}
        return json.dumps({"seed": seed, **fields}, sort_keys=True, default=str)

    def stage1(self, name: str, policy, pre, windows, args, seed: int) -> tuple[torch.Generator, dict, float]:
        """Bring ``policy`` (freshly built) to the end of stage 1: train it, or copy a cached CDAE into it.
        Returns the data generator positioned after stage 1, stage 1's last logged values and its seconds."""
        key = self.key(policy.config, seed)
        if (entry := self._lookup(key)) is not None:
            policy.cdae.load_state_dict(entry["cdae"])
            policy.train_step.fill_(entry["train_step"])
            policy.rng_seed.fill_(entry["rng_seed"])
            data_gen = torch.Generator()
            data_gen.set_state(entry["data_state"])
            print(f"[{name}] stage 1 shared with [{entry['name']}]", flush=True)
            return data_gen, dict(entry["last"]), 0.0
        data_gen = torch.Generator().manual_seed(seed)
        last, seconds = train(name, policy, pre, windows, args, data_gen, range(policy.config.stage1_steps))
        self._store(key, {"name": name, "cdae": copy.deepcopy(policy.cdae.state_dict()),
                          "train_step": int(policy.train_step), "rng_seed": int(policy.rng_seed),
                          "data_state": data_gen.get_state(), "last": last, "threads": torch.get_num_threads()})
        return data_gen, last, seconds


def linked_models(save: Path, variants: list[str], seeds: list[int]) -> list[Path]:
    """The model folders ``save/<variant>/seed<k>`` of a run that are symbolic links: refused before any training
    (the save swaps a folder into place, which would move a link aside and leave its target as it was)."""
    folders = (save / name / f"seed{seed}" for seed in seeds for name in variants)
    return [folder for folder in folders if folder.is_symlink()]


@contextlib.contextmanager
def model_lock(out: Path):
    """Hold ``out``'s lock (``.<name>.lock`` beside it, the dataset writer's ``flock``) for one run, from before
    its training to its save, and first finish or clean up what a killed save left there. Another process
    holding it is a :class:`~lerobot_gralp.data.writer.TargetExistsError`, raised before any training."""
    from lerobot_gralp.data.writer import recover_interrupted_writes, target_lock

    with target_lock(out, what="a model"):
        recover_interrupted_writes(out)
        yield


def save_run(out: Path, policy, pre, post, args, seed: int, train_episodes: list[int]) -> None:
    """The policy, its processors and a train_config.json, the folder layout lerobot-eval --policy.path and
    gralp-diagnose read (the train_config.json records the dataset and the held-out split).

    Call it holding :func:`model_lock`. The folder is written beside ``out`` (``.<name>.partial-<pid>``) and
    swapped onto it only when complete, as the dataset writer swaps a dataset in: a model already at ``out``
    (an earlier run of the same command) is renamed aside and deleted last, so a kill at any point leaves one
    whole model at ``out`` or aside, never a half-written one for a later ``--load``."""
    from lerobot.configs.default import DatasetConfig
    from lerobot.configs.train import TrainPipelineConfig

    from lerobot_gralp.data.writer import replace_folder

    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    try:
        for part in (policy, pre, post):
            part.save_pretrained(tmp)
        record = TrainPipelineConfig(
            dataset=DatasetConfig(repo_id=args.repo_id, root=str(Path(args.root).resolve()),
                                  eval_split=args.eval_split),
            policy=policy.config, seed=seed, steps=policy.config.stage1_steps + policy.config.stage2_steps,
            batch_size=args.batch_size, output_dir=out,
        )
        record._save_pretrained(tmp)
        replace_folder(tmp, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(f"saved to {out} (trained on {len(train_episodes)} episodes)", flush=True)


def run_variant(name: str, overrides: dict, seed: int, args, meta, cache: Stage1Cache, split) -> list[dict]:
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_gralp import diagnostics
    from lerobot_gralp.configuration_gralp import ACTING_FIELDS
    from lerobot_gralp.modeling_gralp import GralpPolicy
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    train_episodes, held_out = split
    if args.load:  # a run saved by an earlier --save: evaluate it again, e.g. with other --acting
        path = f"{args.load}/{name}/seed{seed}"
        policy = GralpPolicy.from_pretrained(path, dataset_meta=meta)
        cfg = policy.config
        pre, post = make_pre_post_processors(cfg, pretrained_path=path)
    else:
        torch.manual_seed(seed)
        overrides = dict(overrides)
        if "normalization_mapping" in overrides:  # JSON gives mode names: {"STATE": "IDENTITY", ...}
            from lerobot.configs.types import NormalizationMode

            default = make_policy_config("gralp").normalization_mapping
            overrides["normalization_mapping"] = {**default, **{k: NormalizationMode(v) for k, v in
                                                                overrides["normalization_mapping"].items()}}
        cfg = make_policy_config("gralp", device="cpu", push_to_hub=False, stage1_steps=args.stage1,
                                 stage2_steps=args.stage2, **overrides)
        policy = make_policy(cfg, ds_meta=meta)
        pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    windows = InMemoryWindows(dataset, policy_delta_indices(cfg, dataset), episodes=train_episodes)
    last, train_s = {}, {"stage1": float("nan"), "stage2": float("nan")}
    if not args.load:
        data_gen, last1, train_s["stage1"] = cache.stage1(name, policy, pre, windows, args, seed)
        last2, train_s["stage2"] = train(name, policy, pre, windows, args, data_gen,
                                         range(cfg.stage1_steps, cfg.stage1_steps + cfg.stage2_steps))
        last = {**last1, **last2}
    policy.eval()
    if args.save:
        save_run(Path(args.save) / name / f"seed{seed}", policy, pre, post, args, seed, train_episodes)
    returns, terminal = diagnostics.dataset_returns(policy, windows)
    frames = torch.nonzero(torch.isin(windows.episode_of, torch.tensor(held_out))).view(-1)
    rows = []
    trained = {key: getattr(cfg, key) for key in ACTING_FIELDS}
    for acting_name, acting in args.acting:
        policy.set_acting(**{**trained, **acting})
        row = {"variant": f"{name}+{acting_name}" if acting_name else name, "seed": seed,
               "overrides": overrides, "acting": acting, "config": {k: getattr(cfg, k) for k in RECORDED_FIELDS},
               "clip": "global" if optimizer_preset(cfg, args).grad_clip_norm > 0 else "per-group",
               "stage1": cfg.stage1_steps, "stage2": cfg.stage2_steps,
               "train_s_stage1": train_s["stage1"], "train_s_stage2": train_s["stage2"],
               "threads": torch.get_num_threads(), "held_out_episodes": held_out}
        if held_out:  # the health report is of held-out episodes only (--eval-split 0 holds none out)
            row.update(diagnostics.health_report(policy, pre, windows, frames, returns, terminal,
                                                 seed=args.diag_seed))
        row.update({f"train_{k}": v for k, v in last.items() if k != "stage"})
        if args.eval_episodes > 0:
            row.update(evaluate(policy, pre, post, args))
        rows.append(row)
    return rows


def make_eval_env(task: str):
    """The env lerobot-eval builds for ``task``: ``RobosuiteGymEnv`` (Lift, PickPlaceCan) or, for
    ``PointMaze<Maze>``, ``PointMazeGoalEnv`` (``--env.type=pointmaze --env.maze=<maze>``), without rendering."""
    if task.startswith("PointMaze"):
        from lerobot_gralp.envs.pointmaze_env import PointMazeGoalEnv

        return PointMazeGoalEnv(task.removeprefix("PointMaze").lower(), render_mode=None)
    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    return RobosuiteGymEnv(task=task)


@torch.no_grad()
def roll_out(task: str, first: int, episodes: int, act, on_reset=None) -> tuple[list[bool], list[int], float]:
    """(success, length) of ``episodes`` episodes in the env lerobot-eval builds for ``task``
    (:func:`make_eval_env`), episode i reset with env seed ``first + i``, and the seconds taken. ``act`` maps the
    observation batch lerobot-eval would feed a policy to a numpy action; ``on_reset(i)`` runs after each env
    reset."""
    from lerobot.envs.utils import preprocess_observation

    env = make_eval_env(task)
    successes, lengths = [], []
    start = time.perf_counter()
    for ep in range(episodes):
        obs, _ = env.reset(seed=first + ep)
        if on_reset is not None:
            on_reset(ep)
        done, steps, info = False, 0, {}
        while not done:
            action = act(preprocess_observation(obs))  # env keys -> policy keys, as lerobot-eval maps them
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        successes.append(bool(info.get("is_success", False)))
        lengths.append(steps)
    env.close()
    return successes, lengths, time.perf_counter() - start


def evaluate(policy, pre, post, args) -> dict:
    from lerobot_gralp.protocol import first_seed

    first = first_seed(args.split)

    def on_reset(ep: int) -> None:
        torch.manual_seed(first + ep)  # CEM's draws: the same per episode whatever ran before
        policy.reset()

    successes, lengths, seconds = roll_out(args.task, first, args.eval_episodes,
                                           lambda batch: post(policy.select_action(pre(batch)))[0].numpy(), on_reset)
    return {"success": float(np.mean(successes)), "mean_len": float(np.mean(lengths)), "eval_split": args.split,
            "eval_seeds": [first, first + args.eval_episodes - 1], "eval_s": seconds,
            "successes": [int(s) for s in successes]}


@functools.cache
def git_commit(repo: Path = Path(__file__).resolve().parent.parent) -> str:  # noqa: B008 (evaluated once)
    """The commit the running code came from, with ``-dirty`` when the package, scripts or configs differ from it
    (a file edited, staged or not yet tracked; git-ignored files such as ``__pycache__`` do not count).

    Read once, at the first call: the scripts that write records (sweep, benchmark_tasks, bc_baseline,
    maze_data_policy) call it as they start, so that a commit made while a long run goes on does not relabel
    that run's records with code it did not run. It names the code of the process that calls it:
    ``benchmark_tasks.py``'s ``lerobot-train`` / ``lerobot-eval`` subprocesses import the package when each
    starts, so leave ``lerobot_gralp/`` alone while such a run goes on.
    """
    try:
        head = subprocess.run(["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=repo,
                              check=True).stdout.strip()
        dirty = bool(subprocess.run(["git", "status", "--porcelain", "--untracked-files=all", "--",
                                     "lerobot_gralp", "scripts", "configs"],  # edited, staged or new (not ignored)
                                    capture_output=True, text=True, cwd=repo, check=True).stdout.strip())
    except (OSError, subprocess.CalledProcessError):
        return "unknown"
    return head + ("-dirty" if dirty else "")


COLUMNS = ("variant", "seed", "success", "mean_len", "q_data_mean", "q_data_max", "mc_return_max", "q_bias_mean",
           "q_mc_spearman", "q_offsupport_minus_data", "q_cem_minus_data", "decode_mse_posterior",
           "decode_mse_shuffled", "train_s_stage1", "train_s_stage2")


def print_table(rows: list[dict]) -> None:
    cols = [c for c in COLUMNS if any(c in r for r in rows)]

    def cell(value) -> str:
        return f"{value:>10.3f}" if isinstance(value, float) else f"{value!s:>10}"

    print("\n" + " | ".join(f"{c[:22]:>10}" for c in cols))
    for row in rows:
        print(" | ".join(cell(row.get(c, "")) for c in cols))
    by_variant: dict[str, list[dict]] = {}
    for row in rows:
        by_variant.setdefault(row["variant"], []).append(row)
    multi = {v: rs for v, rs in by_variant.items() if len(rs) > 1}
    if multi:
        print("\nmean +- std over training seeds (per-seed values in the rows above)")
        for variant, rs in multi.items():
            parts = []
            for c in cols[2:]:
                vals = [r[c] for r in rs if isinstance(r.get(c), float)]
                if vals:
                    parts.append(f"{c} {np.mean(vals):.3f} +- {np.std(vals):.3f}")
            print(f"{variant} (seeds {[r['seed'] for r in rs]}): " + ", ".join(parts))


def recorded_rows(path: Path | None, name: str, seed: int) -> list[dict] | None:
    """The rows of the record at ``path`` when a finished run wrote it (the run is then skipped), else None."""
    if path is None or not path.exists():
        return None
    print(f"[{name}] seed {seed}: {path} exists, skipped", flush=True)
    return json.loads(path.read_text())["rows"]


def parse_acting(parser: argparse.ArgumentParser, specs: list[str]) -> list[tuple[str, dict]]:
    """``--acting NAME=JSON`` values as (name, GralpConfig acting-time overrides); a malformed value or a field that
    is not an acting-time one is a usage error."""
    from lerobot_gralp.configuration_gralp import ACTING_FIELDS

    acting = []
    for spec in specs:
        name, _, settings = spec.partition("=")
        try:
            overrides = json.loads(settings)
        except json.JSONDecodeError as err:
            parser.error(f"--acting {spec!r}: expected NAME=JSON (a JSON object of GralpConfig fields): {err}")
        if not name or not isinstance(overrides, dict):
            parser.error(f"--acting {spec!r}: expected NAME=JSON (a JSON object of GralpConfig fields)")
        if unknown := sorted(set(overrides) - ACTING_FIELDS):
            parser.error(f"--acting {name} sets {unknown}, not acting-time fields; use one of "
                         f"{sorted(ACTING_FIELDS)} (train-time fields go in --variant)")
        acting.append((name, overrides))
    return acting


def main() -> None:
    from lerobot.datasets import LeRobotDatasetMetadata

    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)
    from lerobot_gralp import protocol
    from lerobot_gralp.data.writer import TargetExistsError

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--task", default="Lift", help="task of the success rate: Lift, PickPlaceCan, PointMazeMedium")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                        help="a named set of GralpConfig overrides (repeatable)")
    parser.add_argument("--acting", action="append", default=[], metavar="NAME=JSON",
                        help="acting-time overrides (use_cem, cem_*, planner_min_component_weight, decode_starts, "
                             "n_action_steps) evaluated on "
                             "every trained variant besides its own config, as row VARIANT+NAME (repeatable)")
    parser.add_argument("--base", default="{}", help="JSON overrides shared by all variants")
    parser.add_argument("--stage1", type=int, default=800)
    parser.add_argument("--stage2", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0], help="training seeds (default: 0)")
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--split", choices=("validation", "test"), default="validation",
                        help="env seeds of the rollouts: validation (choose settings) or test (report only)")
    parser.add_argument("--eval-split", type=float, default=protocol.EVAL_SPLIT,
                        help="share of each task's episodes held out of training, LeRobot's rule "
                             f"(default {protocol.EVAL_SPLIT}); the health report uses them")
    parser.add_argument("--diag-seed", type=int, default=0, help="seed of the health report's samples")
    parser.add_argument("--global-clip", action="store_true",
                        help="clip the gradient norm over all parameters at once (LeRobot's clip, GRALP's before "
                             "lerobot_gralp/optim.py) instead of per parameter group")
    parser.add_argument("--log-every", type=int, default=250)
    parser.add_argument("--log-keys", nargs="*", default=["diffusion_loss", "kl", "td_loss", "cql_gap", "q_mean",
                                                          "target_mean", "planner_loss", "grad_norm_critic",
                                                          "grad_norm_planner"])
    parser.add_argument("--results", metavar="DIR", help="write each finished run to DIR/<variant>__seed<k>.json "
                                                          "and skip runs whose file exists")
    parser.add_argument("--stage1-cache", metavar="DIR", help="keep each trained stage 1 in DIR and reuse it in later "
                                                               "sweeps with the same data, seed and stage-1 settings")
    parser.add_argument("--json", help="also write all rows to this file")
    parser.add_argument("--save", metavar="DIR", help="save each trained run (policy, processors, train_config.json) "
                                                       "to DIR/NAME/seedK, a folder lerobot-eval --policy.path and "
                                                       "gralp-diagnose accept; a run whose folder another sweep "
                                                       "holds is skipped, and the sweep then exits with an error "
                                                       "naming it")
    parser.add_argument("--load", metavar="DIR", help="instead of training, load each --variant NAME from "
                                                       "DIR/NAME/seedK (saved by --save; the variant's JSON is "
                                                       "then ignored)")
    parser.add_argument("--acting-only", action="store_true",
                        help="evaluate only the --acting settings, not the trained (or, with --load, saved) "
                             "models' own: with --load when those were measured already, e.g. by the run that "
                             "saved them; when training, to evaluate only a way of acting chosen on validation "
                             "episodes (e.g. a test run). Give it a --results folder of its own, as a later run "
                             "without it would skip the seeds whose file exists")
    args = parser.parse_args()
    git_commit()  # the code this run starts from, before anything can change it
    if args.acting_only and not args.acting:
        parser.error("--acting-only needs at least one --acting")

    base = json.loads(args.base)
    variants = [v.split("=", 1) for v in args.variant] or [["base", "{}"]]
    if args.save and (linked := linked_models(Path(args.save), [name for name, _ in variants], args.seeds)):
        parser.error(f"--save {args.save}: {', '.join(map(str, linked))} is a symbolic link, where a model folder "
                     "is written; pass a --save folder whose models are folders (e.g. the link's target)")
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    split = protocol.split_episodes(list(meta.episodes["tasks"]), args.eval_split)
    if not split[1]:
        print(f"--eval-split {args.eval_split} holds no episode out: no health report (it is of held-out episodes)")
    print(f"{args.repo_id}: training on {len(split[0])} episodes, {len(split[1])} held out {split[1]}", flush=True)
    args.acting = ([] if args.acting_only else [["", {}]]) + [list(a) for a in parse_acting(parser, args.acting)]
    results = Path(args.results) if args.results else None
    if results:
        results.mkdir(parents=True, exist_ok=True)
    data_id = "|".join(str(x) for x in (args.repo_id, Path(args.root).resolve(), args.eval_split, args.batch_size,
                                         torch.get_num_threads()))
    cache, rows, in_use = Stage1Cache(args.stage1_cache, data_id), [], []
    for seed in args.seeds:
        for name, spec in variants:
            path = results / f"{name}__seed{seed}.json" if results else None
            if (recorded := recorded_rows(path, name, seed)) is not None:
                rows.extend(recorded)
                continue
            with contextlib.ExitStack() as held:
                if args.save:  # held from before training to the record
                    saved = Path(args.save) / name / f"seed{seed}"
                    try:
                        held.enter_context(model_lock(saved))
                    except TargetExistsError:  # another sweep trains this (variant, seed) into the same folder
                        print(f"[{name}] seed {seed}: skipped, another process holds {saved} (its "
                              f".{saved.name}.lock)", flush=True)
                        in_use.append(f"{name} seed {seed}")
                        continue
                    if (recorded := recorded_rows(path, name, seed)) is not None:  # by the run that held it
                        rows.extend(recorded)
                        continue
                new = run_variant(name, {**base, **json.loads(spec)}, seed, args, meta, cache, split)
                rows.extend(new)
                if path is not None:
                    record = {"command": "scripts/sweep.py " + shlex.join(sys.argv[1:]), "repo_id": args.repo_id,
                              "root": args.root, "dataset_frames": meta.total_frames,
                              "dataset_episodes": meta.total_episodes,
                              "task": args.task, "base": base, "git": git_commit(), "rows": new}
                    tmp = path.with_suffix(".tmp")
                    tmp.write_text(json.dumps(record, indent=1))
                    tmp.rename(path)
                    print(f"[{name}] seed {seed}: wrote {path}", flush=True)
    print_table(rows)
    if args.json:
        Path(args.json).write_text(json.dumps(rows, indent=2))
    if in_use:
        raise SystemExit(f"error: not run, their --save folders are held by another process: {', '.join(in_use)}; "
                         "run this again once it has finished")


if __name__ == "__main__":
    main()
