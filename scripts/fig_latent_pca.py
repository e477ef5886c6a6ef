#!/usr/bin/env python
"""Latent structure against the skill horizon H (the paper's Fig. 2): docs/fig_latent_pca.png.

    python scripts/fig_latent_pca.py --data runs/pca_can --horizons 1 4 8 12 --seeds 0 1 2 --stage1 1000 \\
        --results results/mechanisms/latent_pca --figure docs/fig_latent_pca.png

The data: scripted PickPlaceCan demos (``--episodes``, env seeds from ``--data-seed``), collected as
``gralp-collect robosuite --task PickPlaceCan`` collects them (``lerobot_gralp.data.collect``, the project's
writer) while the expert's phase (above, descend, grasp, lift, carry, lower, release, retreat) is recorded at
every step; the phases are written beside the dataset (``<data>.phases.json``), not into it. The dataset is
made once and reused.

Per H and training seed, stage 1 (the CDAE) is trained on the training episodes (the ``--eval-split`` rule of
lerobot-train) with the quickstart preset otherwise; every frame of the held-out episodes is then taken as a
segment start and encoded by the posterior (its mean z), labelled with the expert's phase at that frame. The
separation of the phases in latent space is the silhouette coefficient of the phase labels (Euclidean, in
[-1, 1], higher = tighter and more separate clusters), on the full latent and on its 2-D PCA projection (the
figure's plane). The figure shows the PCA of the first seed per H, coloured by phase.

Prints the silhouette per H and seed and mean +- std over seeds (the issue's goal: separation rising with H,
as the paper shows for Kitchen, or a statement of what this data shows). Each finished (H, seed) is written
to ``--results`` as JSON, with the 2-D projection kept for the first seed; a later run skips those.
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

TASK = "PickPlaceCan"
REPO_ID = "local/pca-can"


class PhaseRecorder:
    """The scripted expert, recording its phase after each action (the phase that produced the action)."""

    def __init__(self, expert):
        self.expert = expert
        self.phases: list[str] = []

    def __getattr__(self, name):
        return getattr(self.expert, name)

    def reset(self, *args, **kwargs):
        self.phases = []
        return self.expert.reset(*args, **kwargs)

    def act(self, obs, env):
        action = self.expert.act(obs, env)
        self.phases.append(self.expert.phase)
        return action


def collect(root: Path, episodes: int, seed: int) -> None:
    from lerobot_gralp.data import robosuite_common as rc
    from lerobot_gralp.data.collect import CollectionStats, collect_episodes
    from lerobot_gralp.data.layout import robosuite_layout
    from lerobot_gralp.data.scripted import make_expert
    from lerobot_gralp.data.writer import write_lerobot_dataset
    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    env = RobosuiteGymEnv(task=TASK, episode_length=rc.default_horizon(TASK), obs_type="state", render_mode=None)
    expert = PhaseRecorder(make_expert(TASK))
    stats, phases = CollectionStats(task=TASK), []

    def recorded():
        for episode in collect_episodes(env, expert, episodes=episodes, seed=seed, keep_failures=False,
                                        max_attempts=10 * episodes, task_text=rc.task_text(TASK), stats=stats):
            phases.append(list(expert.phases))
            yield episode

    try:
        write_lerobot_dataset(recorded(), repo_id=REPO_ID, root=root, fps=env.control_freq,
                              layout=robosuite_layout(TASK, ()), robot_type=env.robot.lower(), total=episodes,
                              overwrite=True,
                              gralp_meta={"source": "scripts/fig_latent_pca.py", "task": TASK, "seed": seed},
                              desc=f"collect {TASK}")
    finally:
        env.close()
    print(stats.line())
    phase_file(root).write_text(json.dumps({"phases": list(expert.expert.phases), "episodes": phases}))


def phase_file(root: Path) -> Path:
    return root.with_name(root.name + ".phases.json")


def silhouette(x: np.ndarray, labels: np.ndarray) -> float:
    """Mean silhouette coefficient (Rousseeuw 1987): per point, (b - a) / max(a, b) with a the mean distance to
    the other points of its cluster and b the smallest mean distance to another cluster's points; points of a
    singleton cluster score 0 (as scikit-learn's ``silhouette_score``)."""
    d = np.sqrt(((x[:, None] - x[None]) ** 2).sum(-1))
    clusters = np.unique(labels)
    scores = np.zeros(len(x))
    for i in range(len(x)):
        own = labels == labels[i]
        if own.sum() == 1:
            continue
        a = d[i, own].sum() / (own.sum() - 1)
        b = min(d[i, labels == c].mean() for c in clusters if c != labels[i])
        scores[i] = (b - a) / max(a, b)
    return float(scores.mean())


def pca_2d(x: np.ndarray) -> np.ndarray:
    centred = x - x.mean(0)
    _, _, vt = np.linalg.svd(centred, full_matrices=False)
    return centred @ vt[:2].T


@torch.no_grad()
def held_out_latents(policy, pre, data, labels: dict[int, list[int]]) -> tuple[np.ndarray, np.ndarray]:
    """Posterior means of the segments starting at every held-out frame, and the phase at each start."""
    held = inprocess.windows(policy, data, episodes=data.held_out)
    frames = held.sample_frames
    z = []
    for chunk in frames.split(512):
        w = policy._window(pre(held.get(chunk)))
        z.append(policy.encode_window(w)[:, -1])
    episode, start = held.episode_of[frames], held.ep_start[held.episode_of[frames]]
    phase = np.asarray([labels[int(e)][int(t)] for e, t in zip(episode, frames - start, strict=True)])
    return torch.cat(z).numpy(), phase


def run(args, horizon: int, seed: int, data, labels) -> dict:
    # Eq. 6 uncapped, as the records were made (the default before 2026-12-18)
    policy, pre, _ = inprocess.build(data, seed, horizon=horizon, planner_context=2, zforce_max_norm=None,
                                     stage1_steps=args.stage1, stage2_steps=0)
    gen = torch.Generator().manual_seed(seed)
    seconds = inprocess.train(policy, pre, inprocess.optimizer(policy), inprocess.windows(policy, data),
                              range(args.stage1), args.batch_size, gen, name=f"H={horizon} seed {seed}")
    z, phase = held_out_latents(policy, pre, data, labels)
    if len(z) > args.max_points:  # the silhouette is O(N^2): a fixed subsample of the held-out segments
        keep = np.random.default_rng(seed).choice(len(z), args.max_points, replace=False)
        z, phase = z[keep], phase[keep]
    projected = pca_2d(z)
    row = {"horizon": horizon, "seed": seed, "stage1": args.stage1, "batch_size": args.batch_size,
           "held_out_episodes": data.held_out, "points": len(z), "train_s": seconds,
           "threads": torch.get_num_threads(), "git_commit": git_commit(),
           "silhouette_latent": silhouette(z, phase), "silhouette_pca2": silhouette(projected, phase)}
    if seed == args.seeds[0]:
        row["pca"] = projected.round(4).tolist()
        row["phase"] = phase.tolist()
    return row


def report(rows: list[dict]) -> None:
    print("\nphase separation in latent space (silhouette of the expert's phase labels, held-out segments)")
    print("H | full latent: mean +- std (per seed) | 2-D PCA: mean +- std (per seed)")
    for h in sorted({r["horizon"] for r in rows}):
        mine = sorted((r for r in rows if r["horizon"] == h), key=lambda r: r["seed"])
        cells = []
        for key in ("silhouette_latent", "silhouette_pca2"):
            v = np.asarray([r[key] for r in mine])
            cells.append(f"{v.mean():.3f} +- {v.std():.3f} ({', '.join(f'{x:.3f}' for x in v)})")
        print(f"{h} | {cells[0]} | {cells[1]}")


def figure(rows: list[dict], names: list[str], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drawn = sorted((r for r in rows if "pca" in r), key=lambda r: r["horizon"])
    fig, axes = plt.subplots(1, len(drawn), figsize=(3.3 * len(drawn), 3.5), squeeze=False)
    colours = plt.cm.tab10(np.arange(len(names)))
    for ax, row in zip(axes[0], drawn, strict=True):
        xy, phase = np.asarray(row["pca"]), np.asarray(row["phase"])
        for i, name in enumerate(names):
            sel = phase == i
            ax.scatter(*xy[sel].T, s=4, color=colours[i], label=name)
        ax.set_title(f"H = {row['horizon']} (silhouette {row['silhouette_latent']:.2f})", fontsize=9)
        ax.set_xticks([])
        ax.set_yticks([])
    axes[0, -1].legend(fontsize=7, markerscale=2, loc="center left", bbox_to_anchor=(1, 0.5))
    fig.suptitle("PCA of held-out PickPlaceCan latents, coloured by the expert's phase", fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    print(f"figure: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--data", type=Path, required=True, help="where the dataset is (made if missing)")
    parser.add_argument("--episodes", type=int, default=40)
    parser.add_argument("--data-seed", type=int, default=0)
    parser.add_argument("--horizons", type=int, nargs="+", default=[1, 4, 8, 12])
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    parser.add_argument("--stage1", type=int, default=1500, help="stage-1 steps (the quickstart preset's)")
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-split", type=float, default=0.1)
    parser.add_argument("--max-points", type=int, default=2000)
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--figure", type=Path, default=None)
    args = parser.parse_args()

    if not phase_file(args.data).exists():
        collect(args.data, args.episodes, args.data_seed)
    recorded = json.loads(phase_file(args.data).read_text())
    names = recorded["phases"]
    labels = {i: [names.index(p) for p in ep] for i, ep in enumerate(recorded["episodes"])}
    data = inprocess.load(REPO_ID, str(args.data), args.eval_split)
    args.results.mkdir(parents=True, exist_ok=True)
    for horizon in args.horizons:
        for seed in args.seeds:
            out = args.results / f"H{horizon}__seed{seed}.json"
            if out.exists():
                continue
            row = run(args, horizon, seed, data, labels)
            out.with_suffix(".tmp").write_text(json.dumps(row))
            out.with_suffix(".tmp").rename(out)
            print(f"wrote {out}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted(args.results.glob("H*.json"))]
    report(rows)
    if args.figure:
        figure(rows, names, args.figure)


if __name__ == "__main__":
    main()
