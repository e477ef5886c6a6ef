#!/usr/bin/env python
"""Latent-action sensitivity with and without Z-force (the paper's Fig. 3): docs/fig_zforce.png.

    python scripts/fig_zforce.py --repo-id local/lift-clean --root runs/bench_data/lift-clean \\
        --seeds 0 1 2 --results results/mechanisms/zforce --figure docs/fig_zforce.png

Per training seed, trains stage 1 (the CDAE) twice on the same training episodes, data order and
initialisation: with Z-force (Eq. 6 uncapped, ``BASE``) and without (``use_zforce=False``; state dropout stays on in
both, so the figure isolates the barrier). Then, on segments of the held-out episodes (``--eval-split``), it
takes each segment's posterior mean z, perturbs it by ``r u`` for unit directions u drawn uniformly
(``--directions`` per segment) and radii r = ||delta z||, decodes both latents as acting does (deterministic
DDIM from the fixed starts) and measures ||delta a||: the L2 norm of the change of each decoded action, in the
env's action units, averaged over the H steps of the chunk, then over segments and directions.

Prints, per seed, ||delta a|| at ||delta z|| = 2 for both models and their ratio (the issue's goal: >= 5x; the
paper reads 0.47 vs 0.07), and the held-out reconstruction error of each model from its own posterior latent
and from another segment's (a decoder that ignores z decodes both equally well). Each finished (variant,
seed) is written to ``--results`` as JSON; a later run skips those and redraws the figure from all of them.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inprocess  # noqa: E402
from sweep import git_commit  # noqa: E402

VARIANTS = {"zforce": {}, "no_zforce": {"use_zforce": False}, "zforce_cap2": {"zforce_max_norm": 2.0}}
#: the quickstart preset's architecture (configs/policy/gralp_quickstart.yaml), with Eq. 6 uncapped and one DDIM
#: start: the figure's first records were made so, when these were the defaults (before 2026-12-18);
#: ``zforce_cap2`` is the barrier capped as the defaults now cap it
BASE = {"horizon": 8, "planner_context": 2, "zforce_max_norm": None, "decode_starts": 1}


def unnormalize_actions(post, chunk: torch.Tensor) -> torch.Tensor:
    """(N, H, A) normalised chunks -> env units, through the policy's own postprocessor step by step."""
    n, h, a = chunk.shape
    return post(chunk.reshape(n * h, a)).reshape(n, h, a)


@torch.no_grad()
def sensitivity(policy, pre, post, data, radii: list[float], directions: int, segments: int, seed: int) -> dict:
    held = inprocess.windows(policy, data, episodes=data.held_out)
    gen = torch.Generator().manual_seed(seed)
    frames = held.sample_frames[torch.randperm(len(held.sample_frames), generator=gen)[:segments]]
    batch = pre(held.get(frames))
    w = policy._window(batch)
    s, z = w.boundary[:, -2], policy.encode_window(w)[:, -1]  # the current segment's start state and latent
    base = unnormalize_actions(post, policy.cdae.decode(s, z))  # (N, H, A)
    s_rep, z_rep, base_rep = (x.repeat_interleave(directions, dim=0) for x in (s, z, base))
    u = torch.randn(z_rep.shape, generator=gen)
    u = u / u.norm(dim=-1, keepdim=True)
    delta_a = []
    for r in radii:
        moved = unnormalize_actions(post, policy.cdae.decode(s_rep, z_rep + r * u))
        delta_a.append(float((moved - base_rep).norm(dim=-1).mean()))
    # Held-out reconstruction from the segment's own latent and from another segment's (normalised units).
    actions, valid = w.seg_actions[:, -1], (~w.action_is_pad[:, -1]).float()
    perm = torch.randperm(len(z), generator=gen)

    def mse(latent):
        err = (policy.cdae.decode(s, latent) - actions).pow(2).mean(dim=-1)
        return float((err * valid).sum() / valid.sum())

    return {"radii": radii, "delta_a": delta_a, "mse_posterior": mse(z), "mse_shuffled": mse(z[perm]),
            "latent_norm": float(z.norm(dim=-1).mean()), "segments": len(frames), "directions": directions}


def run(args, variant: str, seed: int, data) -> dict:
    policy, pre, post = inprocess.build(data, seed, **{**BASE, **VARIANTS[variant]}, stage1_steps=args.stage1,
                                        stage2_steps=0)
    batches = inprocess.windows(policy, data)
    gen = torch.Generator().manual_seed(seed)  # the same data order for both variants
    seconds = inprocess.train(policy, pre, inprocess.optimizer(policy), batches, range(args.stage1),
                              args.batch_size, gen, name=f"{variant} seed {seed}")
    row = {"variant": variant, "seed": seed, "overrides": {**BASE, **VARIANTS[variant]}, "stage1": args.stage1,
           "batch_size": args.batch_size, "dataset": args.repo_id, "held_out_episodes": data.held_out,
           "train_s": seconds, "threads": torch.get_num_threads(), "git_commit": git_commit(),
           **sensitivity(policy, pre, post, data, args.radii, args.directions, args.segments, seed=10_000 + seed)}
    return row


def at(row: dict, radius: float) -> float:
    return float(np.interp(radius, row["radii"], row["delta_a"]))


def report(rows: list[dict], radius: float) -> None:
    by_seed = {}
    for row in rows:
        by_seed.setdefault(row["seed"], {})[row["variant"]] = row
    for name, label in (("zforce", "Z-force"), ("zforce_cap2", "Z-force capped at 2")):
        print(f"\n||delta a|| at ||delta z|| = {radius:g} (held-out segments, env action units), {label}")
        print(f"seed | {label} | no Z-force | ratio | MSE own z / other z ({label}) | (no Z-force)")
        ratios = []
        for seed in sorted(by_seed):
            pair = by_seed[seed]
            if name not in pair or "no_zforce" not in pair:
                continue
            on, off = pair[name], pair["no_zforce"]
            ratio = at(on, radius) / at(off, radius)
            ratios.append(ratio)
            print(f"{seed} | {at(on, radius):.3f} | {at(off, radius):.3f} | {ratio:.2f}x | "
                  f"{on['mse_posterior']:.3f} / {on['mse_shuffled']:.3f} | {off['mse_posterior']:.3f} / "
                  f"{off['mse_shuffled']:.3f}")
        if ratios:
            print(f"{label}: ratio over {len(ratios)} seeds: {np.mean(ratios):.2f} +- {np.std(ratios):.2f} "
                  f"(per seed {', '.join(f'{r:.2f}' for r in ratios)}; goal >= 5x)")
    for variant in VARIANTS:
        norms = [r["latent_norm"] for r in rows if r["variant"] == variant]
        if norms:
            print(f"{variant}: mean ||z|| of the held-out posterior latents {np.mean(norms):.2f} "
                  f"(per seed {', '.join(f'{n:.2f}' for n in norms)})")


def figure(rows: list[dict], path: Path, radius: float) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(4.8, 3.6))
    for variant, colour, label in (("zforce", "tab:red", "Z-force, Eq. 6 uncapped"),
                                   ("zforce_cap2", "tab:orange", "Z-force capped at 2 (default)"),
                                   ("no_zforce", "tab:blue", "without Z-force")):
        mine = [r for r in rows if r["variant"] == variant]
        if not mine:
            continue
        radii = np.asarray(mine[0]["radii"])
        curves = np.asarray([r["delta_a"] for r in mine])
        mean, std = curves.mean(0), curves.std(0)
        ax.plot(radii, mean, color=colour, label=f"{label} ({len(mine)} seeds)")
        ax.fill_between(radii, mean - std, mean + std, color=colour, alpha=0.2)
    ax.axvline(radius, color="gray", lw=0.5, ls="--")
    ax.set_xlabel(r"$\|\Delta z\|_2$")
    ax.set_ylabel(r"$\|\Delta a\|_2$ (mean per decoded step)")
    ax.set_title("Latent-action sensitivity, held-out Lift segments", fontsize=9)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=150)
    print(f"figure: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--stage1", type=int, default=1500, help="stage-1 steps (the quickstart preset's)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-split", type=float, default=0.1)
    parser.add_argument("--radii", type=float, nargs="+", default=[0, 0.25, 0.5, 0.75, 1, 1.5, 2, 2.5, 3])
    parser.add_argument("--directions", type=int, default=8)
    parser.add_argument("--segments", type=int, default=256)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--figure", type=Path, default=None)
    parser.add_argument("--only", choices=sorted(VARIANTS), default=None, help="train only this variant")
    args = parser.parse_args()

    data = inprocess.load(args.repo_id, args.root, args.eval_split)
    args.results.mkdir(parents=True, exist_ok=True)
    for seed in args.seeds:
        for variant in VARIANTS:
            out = args.results / f"{variant}__seed{seed}.json"
            if out.exists() or (args.only and variant != args.only):
                continue
            row = run(args, variant, seed, data)
            out.with_suffix(".tmp").write_text(json.dumps(row, indent=1))
            out.with_suffix(".tmp").rename(out)
            print(f"wrote {out}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted(args.results.glob("*.json"))]
    report(rows, 2.0)
    if args.figure:
        figure(rows, args.figure, 2.0)


if __name__ == "__main__":
    main()
