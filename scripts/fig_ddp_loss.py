#!/usr/bin/env python
"""GRALP's loss curves through ``lerobot-train`` in one process and in two (``accelerate launch``) at the same
global batch: docs/fig_ddp_loss.png.

    python scripts/fig_ddp_loss.py --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        --seeds 0 1 --results results/mechanisms/ddp --figure docs/fig_ddp_loss.png

Per training seed, two runs of the quickstart preset (``configs/policy/gralp_quickstart.yaml``) across the
stage switch: one process at batch ``--global-batch`` with the preset's two loader workers, and two
processes (``accelerate launch --multi_gpu --num_processes 2``; gloo on a machine without GPUs) at half that
batch each with one worker each, one torch thread per process. Both runs take the same samples at every step (LeRobot's
sampler is one seeded permutation, which accelerate deals out to the ranks batch by batch); they differ in
the training noise (each rank draws its own stream) and in the order of the gradient sums.

Prints, per stage, the median over log windows of |log loss(2 processes) - log loss(1 process)| for the same
seed beside the same distance between two single-process seeds (the seed-to-seed noise). Each finished run's
log windows are written to ``--results`` as JSON; a later call skips those and redraws the figure from all.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import socket
import statistics
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
from benchmark_training import log_windows  # noqa: E402
from sweep import git_commit  # noqa: E402

#: (stage, logged metric, compared on a log scale): stage 2's total and planner losses go negative (the AWR-
#: weighted negative log-likelihood of a sharpening Gaussian)
KEYS = [(1, "loss", True), (1, "diffusion_loss", True), (1, "kl", True),
        (2, "td_loss", True), (2, "value_loss", True), (2, "planner_loss", False), (2, "q_mean", False)]
#: lerobot-train logs metrics with 3 decimals: log ratios are taken only where both values are >= 10x that
RESOLUTION = 0.001


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def command(args, processes: int, seed: int, out: Path) -> list[str]:
    launcher = [] if processes == 1 else [
        str(BIN / "accelerate"), "launch", "--multi_gpu", f"--num_processes={processes}", "--num_machines=1",
        "--mixed_precision=no", "--dynamo_backend=no", f"--main_process_port={free_port()}"]
    return [*launcher, str(BIN / "lerobot-train"), "--config_path=configs/policy/gralp_quickstart.yaml",
            f"--dataset.repo_id={args.repo_id}", f"--dataset.root={args.root}",
            f"--policy.stage1_steps={args.stage1}", f"--policy.stage2_steps={args.stage2}",
            f"--steps={args.stage1 + args.stage2}", f"--batch_size={args.global_batch // processes}",
            f"--num_workers={max(1, 2 // processes)}", f"--log_freq={args.log_freq}", "--save_checkpoint=false",
            f"--seed={seed}", f"--output_dir={out}"]


def parse(log: str, log_freq: int) -> list[dict]:
    """Every log window of a fresh lerobot-train run's log: its last step (the log prints steps rounded, as
    1K, so they are counted), loss, smp/s and GRALP's per-stage metrics."""
    return [{"step": (i + 1) * log_freq, **w} for i, w in enumerate(log_windows(log))]


def run(args, processes: int, seed: int) -> dict:
    out = Path(args.work) / f"procs{processes}__seed{seed}"
    shutil.rmtree(out, ignore_errors=True)
    cmd = command(args, processes, seed, out)
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled", "OMP_NUM_THREADS": "1"}
    start = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env, cwd=REPO)
    log = proc.stdout + proc.stderr
    if proc.returncode != 0:
        raise RuntimeError(f"{processes} processes, seed {seed} failed:\n{log[-3000:]}")
    if f"Effective batch size: {args.global_batch // processes} x {processes} = {args.global_batch}" not in log:
        raise RuntimeError(f"{processes} processes, seed {seed}: the log does not show {processes} ranks")
    return {"processes": processes, "seed": seed, "global_batch": args.global_batch, "stage1_steps": args.stage1,
            "stage2_steps": args.stage2, "command": " ".join(cmd[cmd.index(str(BIN / "lerobot-train")):]),
            "launcher": " ".join(cmd[:cmd.index(str(BIN / "lerobot-train"))]), "git": git_commit(),
            "train_s": time.perf_counter() - start, "windows": parse(log, args.log_freq)}


def differences(a: dict, b: dict, stage: int, key: str = "loss", log: bool = True) -> list[float]:
    """Per log window of one stage (windows at the same steps): |log a - log b| (``log``; for positive losses,
    windows where both are at least 10x the log's resolution) or |a - b| (for metrics that go negative, as the
    planner's likelihood loss)."""
    import math

    wb = {w["step"]: w for w in b["windows"]}
    pairs = [(w[key], wb[w["step"]][key]) for w in a["windows"]
             if w.get("stage") == stage and wb.get(w["step"], {}).get("stage") == stage and key in w]
    floor = 10 * RESOLUTION
    return [abs(math.log(x) - math.log(y)) if log else abs(x - y) for x, y in pairs
            if not log or (x >= floor and y >= floor)]


def distance(a: dict, b: dict, stage: int, key: str = "loss", log: bool = True) -> float:
    """The median of ``differences`` (nan when no window qualifies)."""
    d = differences(a, b, stage, key, log)
    return statistics.median(d) if d else float("nan")


def report(runs: dict[tuple[int, int], dict]) -> None:
    seeds = sorted({s for _, s in runs})
    for stage, key, log in KEYS:
        same = [differences(runs[(2, s)], runs[(1, s)], stage, key, log) for s in seeds
                if (1, s) in runs and (2, s) in runs]
        noise = [differences(runs[(1, a)], runs[(1, b)], stage, key, log) for i, a in enumerate(seeds)
                 for b in seeds[i + 1:] if (1, a) in runs and (1, b) in runs]

        def show(ds: list[list[float]]) -> str:
            return ", ".join(f"{statistics.median(d):.3f} ({len(d)} windows)" if d else "-" for d in ds) or "-"

        what = "|log ratio|" if log else "|difference|"
        print(f"stage {stage} {key:<15} median {what}: 2 vs 1 process (same seed) {show(same)}; "
              f"1 process, seed vs seed {show(noise)}")
    for (procs, seed), r in sorted(runs.items()):
        rate = statistics.median(w["smp_s"] for w in r["windows"][1:]) if len(r["windows"]) > 1 else float("nan")
        print(f"{procs} process(es), seed {seed}: {r['train_s']:.0f} s, median {rate:.0f} samples/s")


def figure(runs: dict[tuple[int, int], dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    panels = [(1, "loss", "stage 1 loss (CDAE)", True), (2, "td_loss", "stage 2: TD loss", True),
              (2, "planner_loss", "stage 2: planner (AWR) loss", False),
              (2, "q_mean", "stage 2: mean Q on the batch", False)]
    fig, axes = plt.subplots(1, len(panels), figsize=(3.6 * len(panels), 3.4))
    colors = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    seeds = sorted({s for _, s in runs})
    for ax, (stage, key, title, log) in zip(axes, panels, strict=True):
        for (procs, seed), r in sorted(runs.items()):
            ws = [w for w in r["windows"] if w.get("stage") == stage and key in w]
            ax.plot([w["step"] for w in ws], [w[key] for w in ws], color=colors[seeds.index(seed) % len(colors)],
                    ls="-" if procs == 1 else "--", lw=1.2,
                    label=f"seed {seed}, {procs} process{'es' if procs > 1 else ''}")
        ax.set_yscale("log" if log else "linear")
        ax.set_title(title, fontsize=10)
        ax.set_xlabel("step")
    axes[0].legend(fontsize=7)
    g = next(iter(runs.values()))["global_batch"]
    fig.suptitle(f"lerobot-train, global batch {g}: 1 process (solid) vs 2 processes x {g // 2} (dashed)",
                 fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150)
    print(f"wrote {path}")


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--repo-id", required=True)
    p.add_argument("--root", required=True)
    p.add_argument("--seeds", type=int, nargs="+", default=[0, 1])
    p.add_argument("--stage1", type=int, default=300)
    p.add_argument("--stage2", type=int, default=300)
    p.add_argument("--global-batch", type=int, default=64)
    p.add_argument("--log-freq", type=int, default=20)
    p.add_argument("--results", default="results/mechanisms/ddp")
    p.add_argument("--work", default="runs/ddp")
    p.add_argument("--figure", default="docs/fig_ddp_loss.png")
    args = p.parse_args()
    if args.stage1 % args.log_freq:
        p.error("--stage1 must be a multiple of --log-freq (no log window may straddle the stage switch)")
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    runs = {}
    for seed in args.seeds:
        for procs in (1, 2):
            path = results / f"procs{procs}__seed{seed}.json"
            if not path.exists():
                print(f"{procs} process(es), seed {seed}: training", flush=True)
                path.with_suffix(".tmp").write_text(json.dumps(run(args, procs, seed), indent=1) + "\n")
                path.with_suffix(".tmp").rename(path)
            runs[(procs, seed)] = json.loads(path.read_text())
    report(runs)
    figure(runs, Path(args.figure))


if __name__ == "__main__":
    main()
