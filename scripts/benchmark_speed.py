#!/usr/bin/env python
"""Speed of GRALP beside LeRobot's own ACT and diffusion policies, on the same dataset and machine, in one process.

    python scripts/benchmark_speed.py acting --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        [--batch-sizes 1 10] [--calls 48] [--repeats 3] [--threads 1] [--json results/speed/acting.json]
    python scripts/benchmark_speed.py table results/speed/acting.json     # the Markdown table of docs/RESULTS.md
    python scripts/benchmark_speed.py training --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        [--steps 20] [--batch-size 64] [--diffusion '{"num_inference_steps": 10, "noise_scheduler_type": "DDIM"}']

Every policy is built by LeRobot's factory from the dataset's metadata (untrained weights: speed does not depend
on them), so each sees the same observation features.

``acting``: ``select_action`` latency, the normalizer excluded (the observations are normalized once, before
timing; every policy runs the same processor). For each policy and batch size the policy is reset,
``--warmup-chunks`` whole chunks (3) are run as warm-up, then at least ``--calls`` calls, rounded up to whole
chunks, are timed one by one from a chunk boundary: *amortized* is their mean, *boundary* the median of the
calls that planned a chunk, *worst* the slowest. The measurement is repeated ``--repeats`` times, interleaved
over policies and batch sizes, and the medians over repeats are printed, with ratios to ACT (LeRobot's
defaults: 100-step chunks) measured beside it. GRALP's chunk boundary is broken down into the posterior of the
executed chunk (the planner's previous-skill token), the planner, CEM and the DDIM decode. Policies: GRALP's
defaults (32 DDIM starts, a plan every 4 steps), with 1 start, with 1 start and whole 8-step chunks (the
defaults before 2026-12-18), with 32 starts and whole chunks, with the chains' mode instead of their mean
(``decode_aggregate=mode``), eager (``traced_acting=false``), a diagnostic GRALP
with a 4x narrower decoder (those two at 1 start and whole chunks, as first measured), ACT's defaults,
diffusion's defaults and diffusion at the CPU size of the benchmark (``scripts/benchmark_tasks.py``).

``training``: median seconds per batch of LeRobotDataset loading and of one optimizer update for GRALP (each
stage) and diffusion.

``cameras``: the same for GRALP on a dataset with cameras (``gralp-collect robosuite --images``), with its
camera encoder and with ``ignore_image_features=true`` (the state-only policy on the same windows: lerobot-train
loads every frame of the window for every ``observation.*`` key either way), each stage, and samples per second
end to end (loading + update):

    python scripts/benchmark_speed.py cameras --repo-id local/lift-img --root runs/bench_data/lift-img \
        [--steps 10] [--batch-size 64] [--gralp '{"planner_context": 2}']
"""

from __future__ import annotations

import argparse
import json
import math
import statistics
import time
from pathlib import Path

import torch


def build(policy_type: str, repo_id: str, root: str, overrides: dict, dataset: bool = True):
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata
    from lerobot.datasets.factory import resolve_delta_timestamps
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    meta = LeRobotDatasetMetadata(repo_id, root=root)
    cfg = make_policy_config(policy_type, device="cpu", push_to_hub=False, **overrides)
    ds = LeRobotDataset(repo_id, root=root, delta_timestamps=resolve_delta_timestamps(cfg, meta)) if dataset else None
    policy = make_policy(cfg, ds_meta=meta)
    pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    return cfg, ds, policy, pre, post


# ---------------------------------------------------------------------------------------------
# acting
# ---------------------------------------------------------------------------------------------
def cpu_sized_diffusion() -> dict:
    """The diffusion overrides of the benchmark's CPU-sized baseline (its ``--policy.*`` flags)."""
    from benchmark_tasks import METHODS

    overrides = {}
    for flag in METHODS["diffusion"].flags:
        key, value = flag.removeprefix("--policy.").split("=", 1)
        if key != "type":
            try:
                overrides[key] = json.loads(value)
            except json.JSONDecodeError:
                overrides[key] = value
    return overrides


#: name -> (policy type, config overrides); ACT (LeRobot's defaults: 100-step chunks) is always measured
#: The GRALP rows other than "gralp" (the defaults: 32 starts, a plan every 4 steps) pin the acting settings they
#: were first measured with (before 2026-12-18 the defaults were 1 start and whole 8-step chunks).
WHOLE_CHUNKS_ONE_START = {"decode_starts": 1, "n_action_steps": 8}
POLICIES = {
    "gralp": ("gralp", {}),
    "gralp 1 start": ("gralp", {"decode_starts": 1}),
    "gralp 1 start, whole chunks": ("gralp", WHOLE_CHUNKS_ONE_START),
    "gralp decode_starts=32": ("gralp", {"decode_starts": 32, "n_action_steps": 8}),
    "gralp decode mode": ("gralp", {"decode_aggregate": "mode"}),  # the defaults, the chains' mode (20 shift steps)
    "gralp eager": ("gralp", {"traced_acting": False, **WHOLE_CHUNKS_ONE_START}),
    # a diagnostic, not a setting to use: 16x fewer decoder weights, to see how much of the decode is weight traffic
    "gralp narrow decoder": ("gralp", {"decoder_hidden_dim": 128, **WHOLE_CHUNKS_ONE_START}),
    "act": ("act", {}),
    "diffusion": ("diffusion", {}),
    "diffusion cpu-sized": ("diffusion", None),  # the benchmark's CPU size (scripts/benchmark_tasks.py)
}


class Stopwatch:
    """Wraps ``GralpPolicy._act`` (every acting module's call) to collect its wall-clock seconds per module."""

    def __init__(self, policy):
        self.seconds: dict[str, list[float]] = {}
        inner = policy._act

        def timed(name, *inputs):
            start = time.perf_counter()
            out = inner(name, *inputs)
            self.seconds.setdefault(name, []).append(time.perf_counter() - start)
            return out

        policy._act = timed


def observations(ds, pre, batch_size: int) -> dict:
    """The first ``batch_size`` frames' observations, batched and normalized by the policy's processor."""
    frames = [ds.hf_dataset[i] for i in range(batch_size)]
    keys = [k for k in frames[0] if k.startswith("observation.")]
    batch = {k: torch.stack([torch.as_tensor(f[k], dtype=torch.float32) for f in frames]) for k in keys}
    return {k: v for k, v in pre(batch).items() if k in keys}


@torch.no_grad()
def time_acting(policy, obs: dict, chunk: int, calls: int, warmup_chunks: int) -> dict:
    """Per-call seconds of ``select_action`` over whole chunks from a chunk boundary, after warm-up chunks."""
    policy.eval()
    policy.reset()
    for _ in range(warmup_chunks * chunk):  # GRALP's traces are made on the first call, optimized on the second
        policy.select_action(obs)
    policy.reset()  # the next call is a chunk boundary
    n = math.ceil(calls / chunk) * chunk
    seconds = []
    for _ in range(n):
        start = time.perf_counter()
        policy.select_action(obs)
        seconds.append(time.perf_counter() - start)
    boundaries = seconds[::chunk]
    return {"amortized_ms": 1e3 * sum(seconds) / n, "boundary_ms": 1e3 * statistics.median(boundaries),
            "worst_ms": 1e3 * max(seconds), "calls": n}


def acting(args) -> None:
    torch.set_num_threads(args.threads)
    policies = {}  # name -> (policy, chunk, observations per batch size, stopwatch or None, parameters)
    for name, (ptype, overrides) in POLICIES.items():
        if name not in args.policies and name != "act":
            continue
        torch.manual_seed(0)
        overrides = cpu_sized_diffusion() if overrides is None else overrides
        cfg, ds, policy, pre, _ = build(ptype, args.repo_id, args.root, overrides)
        watch = None
        if ptype == "gralp":
            policy._warned_untrained_stage2 = True  # untrained on purpose: timing only
            watch = Stopwatch(policy)
        chunk = cfg.action_steps if ptype == "gralp" else cfg.n_action_steps
        n_params = sum(p.numel() for p in policy.parameters())
        policies[name] = (policy, chunk, {b: observations(ds, pre, b) for b in args.batch_sizes}, watch, n_params)

    runs: dict[tuple[str, int], list[dict]] = {}
    for _ in range(args.repeats):
        for name, (policy, chunk, obs, watch, _) in policies.items():
            for b in args.batch_sizes:
                if watch is not None:
                    watch.seconds.clear()
                row = time_acting(policy, obs[b], chunk, args.calls, args.warmup_chunks)
                if watch is not None:  # medians per call of each acting module
                    row.update({f"{k}_ms": 1e3 * statistics.median(v) for k, v in watch.seconds.items()})
                runs.setdefault((name, b), []).append(row)

    rows = []
    for (name, b), reps in runs.items():
        med = {k: statistics.median(r[k] for r in reps) for k in reps[0]}
        rows.append({"policy": name, "batch": b, "chunk": policies[name][1], "params_M": policies[name][4] / 1e6,
                     **med})
    act = {r["batch"]: r for r in rows if r["policy"] == "act"}
    print(f"\nselect_action, medians of {args.repeats} interleaved repeats, torch threads {args.threads}, "
          f"torch {torch.__version__}")
    head = (f"{'policy':<24}{'batch':>6}{'chunk':>6}{'params':>8}{'amortized ms':>14}{'x ACT':>7}{'boundary ms':>13}"
            f"{'worst ms':>10}  boundary: planner / CEM / decode ms; posterior (at the boundary)")
    print(head)
    for r in rows:
        breakdown = (f"{r['planner_ms']:.2f} / {r['cem_ms']:.2f} / {r['decode_ms']:.2f}; {r["posterior_ms"]:.2f}"
                     if "cem_ms" in r else "")
        ratio = r["amortized_ms"] / act[r["batch"]]["amortized_ms"]
        print(f"{r['policy']:<24}{r['batch']:>6}{r['chunk']:>6}{r['params_M']:>7.1f}M{r['amortized_ms']:>14.3f}"
              f"{ratio:>7.2f}{r['boundary_ms']:>13.2f}{r['worst_ms']:>10.2f}  {breakdown}")
    summary = {"threads": args.threads, "repeats": args.repeats, "calls": args.calls,
               "warmup_chunks": args.warmup_chunks, "repo_id": args.repo_id, "torch": torch.__version__, "rows": rows}
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(summary, indent=1) + "\n")
    print(json.dumps(summary))


def table(args) -> None:
    """The Markdown table of ``acting --json`` files, as docs/RESULTS.md quotes it."""
    print("| threads | policy | batch | chunk | parameters | amortized ms | x ACT | boundary ms | worst ms "
          "| boundary: posterior / planner / CEM / decode ms |")
    print("|---|---|---|---|---|---|---|---|---|---|")
    for path in args.files:
        summary = json.loads(Path(path).read_text())
        act = {r["batch"]: r for r in summary["rows"] if r["policy"] == "act"}
        for r in summary["rows"]:
            parts = ("posterior_ms", "planner_ms", "cem_ms", "decode_ms")
            breakdown = " / ".join(f"{r[k]:.2f}" for k in parts) if all(k in r for k in parts) else ""
            ratio = f"{r['amortized_ms'] / act[r['batch']]['amortized_ms']:.2f}" if r["batch"] in act else "-"
            print(f"| {summary['threads']} | {r['policy']} | {r['batch']} | {r['chunk']} | {r['params_M']:.1f}M "
                  f"| {r['amortized_ms']:.2f} | {ratio} | {r['boundary_ms']:.1f} | {r['worst_ms']:.1f} | {breakdown} |")


# ---------------------------------------------------------------------------------------------
# training
# ---------------------------------------------------------------------------------------------
def time_training(policy, dataset, pre, steps: int, batch_size: int) -> tuple[float, float]:
    """Median seconds per batch for (data loading, update)."""
    loader = torch.utils.data.DataLoader(dataset, batch_size=batch_size, shuffle=True, num_workers=0,
                                         drop_last=True)
    params = policy.get_optim_params()
    optimizer = torch.optim.Adam(params if isinstance(params, list) else list(params), lr=1e-4)
    policy.train()
    load_times, update_times = [], []
    it = iter(loader)
    for _ in range(steps + 2):  # the first two are warm-up
        t0 = time.perf_counter()
        try:
            batch = next(it)
        except StopIteration:
            it = iter(loader)
            batch = next(it)
        batch = pre(batch)
        t1 = time.perf_counter()
        loss, _ = policy.forward(batch)
        loss.backward()
        optimizer.step()
        optimizer.zero_grad()
        if hasattr(policy, "update"):
            policy.update()
        t2 = time.perf_counter()
        load_times.append(t1 - t0)
        update_times.append(t2 - t1)
    return statistics.median(load_times[2:]), statistics.median(update_times[2:])


def training(args) -> None:
    torch.manual_seed(0)
    rows = {}
    cfg, ds, gralp, pre, _ = build("gralp", args.repo_id, args.root, {"stage1_steps": args.steps + 2})
    rows["gralp stage 1"] = time_training(gralp, ds, pre, args.steps, args.batch_size)
    rows["gralp stage 2"] = time_training(gralp, ds, pre, args.steps, args.batch_size)
    dcfg, dds, diffusion, dpre, _ = build("diffusion", args.repo_id, args.root, json.loads(args.diffusion))
    rows["diffusion"] = time_training(diffusion, dds, dpre, args.steps, args.batch_size)

    n_params = {name: sum(p.numel() for p in pol.parameters())
                for name, pol in (("gralp", gralp), ("diffusion", diffusion))}
    print(f"\nbatch size {args.batch_size}, {args.steps} timed steps each, CPU threads {torch.get_num_threads()}")
    print(f"parameters: gralp {n_params['gralp'] / 1e6:.1f}M, diffusion {n_params['diffusion'] / 1e6:.1f}M "
          f"(overrides {args.diffusion})")
    print(f"{'policy':<16}{'load s/batch':>14}{'update s/batch':>16}")
    for name, (load, upd) in rows.items():
        print(f"{name:<16}{load:>14.4f}{upd:>16.4f}")
    d_load, d_upd = rows["diffusion"]
    for stage in ("gralp stage 1", "gralp stage 2"):
        load, upd = rows[stage]
        print(f"ratio {stage} / diffusion: loading {load / d_load:.3g}x, update {upd / d_upd:.3g}x "
              f"(diffusion's update takes {d_upd / upd:.3g}x as long)")


def cameras(args) -> None:
    torch.manual_seed(0)
    overrides = json.loads(args.gralp)
    rows = {}
    for name, extra in (("cameras", {}), ("state only", {"ignore_image_features": True})):
        cfg, ds, policy, pre, _ = build("gralp", args.repo_id, args.root,
                                        {"stage1_steps": args.steps + 2, **overrides, **extra})
        n_params = sum(p.numel() for p in policy.cameras.parameters()) if policy.cameras is not None else 0
        for stage in (1, 2):
            rows[f"{name}, stage {stage}"] = (*time_training(policy, ds, pre, args.steps, args.batch_size), n_params)
        frames = len(cfg.observation_delta_indices)
    print(f"\nbatch size {args.batch_size}, {args.steps} timed steps each, {frames} frames per sample, "
          f"CPU threads {torch.get_num_threads()}, overrides {overrides}")
    print(f"{'policy':<22}{'encoder params':>16}{'load s/batch':>14}{'update s/batch':>16}{'samples/s':>11}")
    for name, (load, upd, n_params) in rows.items():
        print(f"{name:<22}{n_params:>16,}{load:>14.3f}{upd:>16.3f}{args.batch_size / (load + upd):>11.1f}")


def main() -> None:
    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="part", required=True)
    for name in ("acting", "training", "cameras"):
        p = sub.add_parser(name)
        p.add_argument("--repo-id", required=True)
        p.add_argument("--root", required=True)
    sub.add_parser("table").add_argument("files", nargs="+", help="JSON files written by acting --json")
    a = sub.choices["acting"]
    a.add_argument("--policies", nargs="+", choices=list(POLICIES), default=list(POLICIES),
                   help="policies to time beside ACT (default: all)")
    a.add_argument("--batch-sizes", type=int, nargs="+", default=[1, 10])
    a.add_argument("--calls", type=int, default=48, help="timed select_action calls (rounded up to whole chunks)")
    a.add_argument("--repeats", type=int, default=3)
    a.add_argument("--warmup-chunks", type=int, default=3, help="untimed whole chunks before each measurement")
    a.add_argument("--threads", type=int, default=1, help="torch CPU threads")
    a.add_argument("--json", help="also write the summary to this file")
    t = sub.choices["training"]
    t.add_argument("--steps", type=int, default=20, help="timed training steps per policy and stage")
    t.add_argument("--batch-size", type=int, default=64)
    t.add_argument("--diffusion", default="{}",
                   help='JSON DiffusionConfig overrides, e.g. \'{"num_inference_steps": 10, '
                        '"noise_scheduler_type": "DDIM"}\' (default: LeRobot\'s defaults)')
    c = sub.choices["cameras"]
    c.add_argument("--steps", type=int, default=10, help="timed training steps per variant and stage")
    c.add_argument("--batch-size", type=int, default=64)
    c.add_argument("--gralp", default="{}", help="JSON GralpConfig overrides for both variants")
    args = parser.parse_args()
    {"acting": acting, "training": training, "table": table, "cameras": cameras}[args.part](args)


if __name__ == "__main__":
    main()
