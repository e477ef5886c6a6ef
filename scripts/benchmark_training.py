#!/usr/bin/env python
"""Training throughput of GRALP beside LeRobot's ACT and diffusion, through the real ``lerobot-train``, on the
same dataset, machine and batch size; and where LeRobotDataset's loading time goes.

    python scripts/benchmark_training.py lerobot-train --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        [--policies gralp "gralp quickstart" "act cpu-sized" "diffusion cpu-sized"] [--workers 0 1 2] \\
        [--steps 60] [--log-freq 10] [--batch-size 64] [--results results/speed/training]
    python scripts/benchmark_training.py loading --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        [--samples 300] [--json results/speed/loading.json]
    python scripts/benchmark_training.py table results/speed/training     # the table of docs/RESULTS.md

``lerobot-train``: each (policy, loader workers) pair is one ``lerobot-train`` run of ``--steps`` steps with
``OMP_NUM_THREADS`` torch threads per process (1 unless set), logging every ``--log-freq`` steps and saving
nothing. The first log window is warm-up; the medians over the others of the log's ``smp/s`` (samples per
second of the whole step), ``updt_s`` (forward, backward and optimizer step) and ``data_s`` (waiting for the
batch and preprocessing it) are reported, GRALP's per stage (it runs half the steps in each). With 0 workers
the trainer loads the batch itself, so ``B / updt_s`` is the update alone and ``B / data_s`` the loading
alone. Peak memory is the largest summed resident set of the run's process tree (trainer and loader
workers), sampled every 0.1 s. Each run is written to ``--results`` as ``<policy>__workers<k>.json`` when it
finishes; a later call skips the runs already there.

``loading``: milliseconds per sample of ``LeRobotDataset.__getitem__`` with the delta windows each policy's
config asks for (LeRobot's ``resolve_delta_timestamps``), and for GRALP the same split into the frame's row,
the window indices and each windowed key, each key further into ``datasets``' column lookup and the
formatting of the window's rows; for comparison, the same windows read from one-column views of the dataset
(only the queried column formatted: what a reader could do, not what LeRobot 0.6.1 does).
"""

from __future__ import annotations

import argparse
import json
import os
import random
import re
import shutil
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import psutil

REPO = Path(__file__).resolve().parent.parent
BIN = Path(sys.executable).parent
sys.path.insert(0, str(REPO))

from benchmark_tasks import METHODS  # noqa: E402  (scripts/ is on sys.path when a script here runs)
from sweep import git_commit  # noqa: E402

#: name -> lerobot-train flags (GRALP's stage steps are added per run)
POLICIES: dict[str, list[str]] = {
    "gralp": ["--policy.type=gralp"],
    "gralp quickstart": ["--config_path=configs/policy/gralp_quickstart.yaml"],
    # the reward derived from next.success instead of a next.reward window (the same reward on sparse-success data)
    "gralp quickstart reward_from=success": ["--config_path=configs/policy/gralp_quickstart.yaml",
                                             "--policy.reward_from=success"],
    "act": ["--policy.type=act"],
    "act cpu-sized": list(METHODS["act"].flags),
    "diffusion": ["--policy.type=diffusion"],
    "diffusion cpu-sized": list(METHODS["diffusion"].flags),
}
#: a training log line of lerobot-train: step, samples, episodes, epochs (printed rounded, as 1K), then metrics
LOG_LINE = re.compile(r"step:\S+ smpl:\S+ ep:\S+ epch:\S+ (.*)")
PARAMS = re.compile(r"num_learnable_params=(\d+)")


class PeakMemory:
    """The largest summed RSS (MiB) of a process and its descendants, sampled in a thread."""

    def __init__(self, pid: int, every: float = 0.1):
        self.peak, self._proc, self._every, self._stop = 0.0, psutil.Process(pid), every, threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                procs = [self._proc, *self._proc.children(recursive=True)]
                self.peak = max(self.peak, sum(p.memory_info().rss for p in procs) / 2**20)
            except psutil.Error:
                pass
            self._stop.wait(self._every)

    def stop(self) -> float:
        self._stop.set()
        self._thread.join()
        return self.peak


def log_windows(log: str) -> list[dict[str, float]]:
    """Every log window of a lerobot-train log: its metrics by name (loss, grdn, lr, updt_s, data_s, smp/s as
    ``smp_s``, and the policy's own, as GRALP's ``stage``)."""
    return [{name.replace("/", "_"): float(value) for name, value in re.findall(r"([\w/]+):(\S+)", m[1])}
            for m in LOG_LINE.finditer(log)]


def parse_log(log: str) -> tuple[list[dict], int | None]:
    """The log windows of a lerobot-train log (updt_s, data_s, smp/s, GRALP's stage or None) and its
    parameters."""
    windows = [{"stage": None, **w} for w in log_windows(log)]
    params = PARAMS.search(log)
    return windows, int(params[1]) if params else None


def summarize(windows: list[dict], batch_size: int) -> list[dict]:
    """Medians over the log windows after the first, per GRALP stage (one row for other policies); windows that
    straddle GRALP's stage switch (a fractional stage) are left out."""
    rows = []
    stages = sorted({w["stage"] for w in windows[1:] if w["stage"] in (None, 1.0, 2.0)}, key=lambda s: s or 0)
    for stage in stages:
        ws = [w for w in windows[1:] if w["stage"] == stage]
        med = {k: statistics.median(w[k] for w in ws) for k in ("smp_s", "updt_s", "data_s")}
        rows.append({"stage": None if stage is None else int(stage), "windows": len(ws), **med,
                     "update_alone_smp_s": batch_size / med["updt_s"],
                     "loading_alone_smp_s": batch_size / med["data_s"] if med["data_s"] > 0 else None})
    return rows


def train_run(args, name: str, workers: int) -> dict:
    flags = list(POLICIES[name])
    if name.startswith("gralp"):  # GRALP's entries: half the steps in each stage
        flags += [f"--policy.stage1_steps={args.steps // 2}", f"--policy.stage2_steps={args.steps - args.steps // 2}"]
    out = Path(tempfile.mkdtemp(prefix="gralp_tp_")) / "run"
    cmd = [str(BIN / "lerobot-train"), *flags, f"--dataset.repo_id={args.repo_id}", f"--dataset.root={args.root}",
           "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false", f"--steps={args.steps}",
           f"--batch_size={args.batch_size}", f"--num_workers={workers}", f"--log_freq={args.log_freq}",
           "--save_checkpoint=false", "--seed=0", f"--output_dir={out}"]
    env = {**os.environ, "HF_HUB_OFFLINE": "1", "WANDB_MODE": "disabled",
           "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    start = time.perf_counter()
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env, cwd=REPO)
    memory = PeakMemory(proc.pid)
    log, _ = proc.communicate()
    peak = memory.stop()
    seconds = time.perf_counter() - start
    shutil.rmtree(out.parent, ignore_errors=True)
    if proc.returncode != 0:
        raise RuntimeError(f"{name} (workers {workers}) failed:\n{log[-3000:]}")
    windows, params = parse_log(log)
    if len(windows) < 2:
        raise RuntimeError(f"{name}: fewer than two log windows; raise --steps or lower --log-freq")
    return {"policy": name, "workers": workers, "params_M": params / 1e6 if params else None,
            "peak_rss_mib": peak, "run_s": seconds, "stages": summarize(windows, args.batch_size)}


def lerobot_train(args) -> None:
    results = Path(args.results)
    results.mkdir(parents=True, exist_ok=True)
    for name in args.policies:
        for workers in args.workers:
            path = results / f"{name.replace(' ', '_')}__workers{workers}.json"
            if path.exists():
                print(f"{path} exists: skipped")
                continue
            run = {**train_run(args, name, workers), "repo_id": args.repo_id, "batch_size": args.batch_size,
                   "steps": args.steps, "log_freq": args.log_freq, "cpus": os.cpu_count(),
                   "omp_threads": os.environ.get("OMP_NUM_THREADS", "1"), "git": git_commit()}
            path.with_suffix(".tmp").write_text(json.dumps(run, indent=1) + "\n")
            path.with_suffix(".tmp").rename(path)
            for s in run["stages"]:
                stage = f" stage {s['stage']}" if s["stage"] else ""
                print(f"{name}{stage}, workers {workers}: {s['smp_s']:.0f} samples/s (updt_s {s['updt_s']:.3f}, "
                      f"data_s {s['data_s']:.3f}), peak RSS {run['peak_rss_mib']:.0f} MiB", flush=True)
    print_table(load_runs([results]))


def load_runs(paths: list[Path]) -> list[dict]:
    """The run records in the given folders (or files), in the order of POLICIES, then of workers."""
    files = [f for p in paths for f in (sorted(p.glob("*.json")) if p.is_dir() else [p])]
    runs = [json.loads(f.read_text()) for f in files]
    return sorted(runs, key=lambda r: (list(POLICIES).index(r["policy"]), r["workers"]))


def print_table(runs: list[dict]) -> None:
    """The Markdown table docs/RESULTS.md quotes: samples/s per policy, stage and loader workers."""
    workers = sorted({r["workers"] for r in runs})
    rows: dict[tuple[str, int | None], dict] = {}
    for run in runs:
        for s in run["stages"]:
            row = rows.setdefault((run["policy"], s["stage"]), {"params_M": run["params_M"], "by_workers": {},
                                                                 "steps": run["steps"]})
            row["by_workers"][run["workers"]] = (s, run["peak_rss_mib"])
    first = runs[0]
    print(f"\nlerobot-train on {first['repo_id']}, batch {first['batch_size']}, "
          f"OMP_NUM_THREADS={first['omp_threads']}, {first['cpus']} CPUs")
    print("| policy | parameters | steps | " + " | ".join(f"samples/s, {w} workers" for w in workers)
          + " | update alone, samples/s | loading alone, samples/s | peak RSS MiB, "
          + " / ".join(str(w) for w in workers) + " workers |")
    print("|---|---|---|" + "---|" * len(workers) + "---|---|---|")
    for (policy, stage), row in rows.items():
        by = row["by_workers"]
        alone = by.get(0, (None, None))[0]
        cells = [f"{by[w][0]['smp_s']:.0f}" if w in by else "-" for w in workers]
        update = f"{alone['update_alone_smp_s']:.0f}" if alone else "-"
        loading = f"{alone['loading_alone_smp_s']:.0f}" if alone and alone["loading_alone_smp_s"] else "-"
        peak = " / ".join(f"{by[w][1]:.0f}" if w in by else "-" for w in workers)
        label = f"{policy}, stage {stage}" if stage else policy
        print(f"| {label} | {row['params_M']:.2f}M | {row['steps']} | " + " | ".join(cells)
              + f" | {update} | {loading} | {peak} |")


def table(args) -> None:
    print_table(load_runs([Path(p) for p in args.files]))


# ---------------------------------------------------------------------------------------------
# loading
# ---------------------------------------------------------------------------------------------
def windowed_dataset(policy_type: str, repo_id: str, root: str, overrides: dict):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy_config

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    cfg = make_policy_config(policy_type, device="cpu", push_to_hub=False, **overrides)
    deltas = resolve_delta_timestamps(cfg, meta)
    return LeRobotDataset(repo_id, root=root, delta_timestamps=deltas), deltas


def ms_per_call(fn, indices: list[int]) -> float:
    for i in indices[:20]:
        fn(i)
    start = time.perf_counter()
    for i in indices:
        fn(i)
    return 1e3 * (time.perf_counter() - start) / len(indices)


def loading(args) -> None:
    import torch

    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)

    torch.set_num_threads(1)
    configs = {"gralp": ("gralp", {}), "gralp reward_from=success": ("gralp", {"reward_from": "success"}),
               "gralp quickstart": ("gralp", {"planner_context": 2}),
               "act": ("act", {}), "act cpu-sized": ("act", {"chunk_size": 20, "n_action_steps": 10}),
               "diffusion cpu-sized": ("diffusion", {"horizon": 16, "n_action_steps": 8}),
               "no windows": ("act", {"chunk_size": 1, "n_action_steps": 1})}
    rows = []
    for name, (ptype, overrides) in configs.items():
        ds, deltas = windowed_dataset(ptype, args.repo_id, args.root, overrides)
        rng = random.Random(0)
        indices = [rng.randrange(len(ds)) for _ in range(args.samples)]
        frames = {k: len(v) for k, v in deltas.items()} if deltas else {}
        row = {"config": name, "windows": frames, "columns": len(ds.hf_dataset.column_names),
               "getitem_ms": ms_per_call(ds.__getitem__, indices)}
        if name == "gralp":
            row["split_ms"] = split_getitem(ds, indices)
        rows.append(row)
        print(f"{name}: {row['getitem_ms']:.2f} ms per sample; windows {frames}", flush=True)
    gralp = next(r for r in rows if r["config"] == "gralp")
    print(f"\nGRALP's __getitem__ ({gralp['getitem_ms']:.2f} ms, {gralp['columns']} dataset columns), split:")
    for part, ms in gralp["split_ms"].items():
        print(f"  {part:<48}{ms:>7.2f} ms")
    parts = sum(ms for part, ms in gralp["split_ms"].items() if not part.startswith("(comparison)"))
    print(f"  {'the rest (LeRobot bookkeeping: dict merges, task lookup)':<48}{gralp['getitem_ms'] - parts:>7.2f} ms")
    summary = {"repo_id": args.repo_id, "samples": args.samples, "rows": rows}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")


def split_getitem(ds, indices: list[int]) -> dict[str, float]:
    """LeRobot 0.6.1's ``DatasetReader.get_item`` for a state dataset, step by step (same calls, timed apart)."""
    import torch

    reader = ds._ensure_reader()
    hf = reader.hf_dataset
    rows = {i: hf[i] for i in indices}
    queries = {i: reader._get_query_indices(rows[i]["index"].item(), rows[i]["episode_index"].item())[0]
               for i in indices}
    out = {"the frame's row (hf_dataset[idx])": ms_per_call(lambda i: hf[i], indices),
           "window indices and padding masks": ms_per_call(
               lambda i: reader._get_query_indices(rows[i]["index"].item(), rows[i]["episode_index"].item()),
               indices)}
    for key in reader.delta_indices:
        frames = len(reader.delta_indices[key])
        out[f"{key} ({frames} frames): column lookup hf_dataset[key]"] = ms_per_call(lambda i, k=key: hf[k], indices)
        out[f"{key} ({frames} frames): its rows, formatted and stacked"] = ms_per_call(
            lambda i, k=key, c=hf[key]: torch.stack(c[queries[i][k]]), indices)
    # For comparison (not what LeRobot does): the same windows read from one-column views made once, so that
    # only the queried column of the window's rows is formatted.
    for key in reader.delta_indices:
        one = hf.select_columns([key])
        out[f"(comparison) {key} from a one-column view"] = ms_per_call(
            lambda i, k=key, v=one: torch.stack(v[queries[i][k]][k]), indices)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="part", required=True)
    for name in ("lerobot-train", "loading"):
        p = sub.add_parser(name)
        p.add_argument("--repo-id", required=True)
        p.add_argument("--root", required=True)
    sub.add_parser("table").add_argument("files", nargs="+", help="folders (or files) written by lerobot-train")
    t = sub.choices["lerobot-train"]
    t.add_argument("--policies", nargs="+", choices=list(POLICIES),
                   default=["gralp", "gralp quickstart", "act cpu-sized", "diffusion cpu-sized"])
    t.add_argument("--workers", type=int, nargs="+", default=[0, 1, 2], help="--num_workers values")
    t.add_argument("--steps", type=int, default=60)
    t.add_argument("--log-freq", type=int, default=10)
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--results", default="results/speed/training", help="one JSON per finished run")
    sub.choices["loading"].add_argument("--samples", type=int, default=300)
    sub.choices["loading"].add_argument("--json", help="write the measurements here")
    args = parser.parse_args()
    {"lerobot-train": lerobot_train, "loading": loading, "table": table}[args.part](args)


if __name__ == "__main__":
    main()
