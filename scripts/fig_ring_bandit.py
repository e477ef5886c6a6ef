#!/usr/bin/env python
"""Conservative value-guided planning on a multi-modal 2-D ring bandit (the paper's Fig. 4): its figures in docs/.

    python scripts/fig_ring_bandit.py --seeds $(seq 0 19) --stage1 300 --stage2 600 --batch-size 256 \\
        --results results/mechanisms/ring_bandit_defaults --figure docs/fig_ring_bandit_defaults.png
    # the committed figure of the earlier defaults (Eq. 6 uncapped, one start):
    python scripts/fig_ring_bandit.py --earlier-defaults --seeds $(seq 0 19) --stage1 300 --stage2 600 \\
        --batch-size 256 --extra cql_alpha0.05 --results results/mechanisms/ring_bandit \\
        --figure docs/fig_ring_bandit.png

The data: one-step episodes from a constant state; the 2-D action lies on a ring of radius 1 in six modes
(angles 0, 60, ..., 300 degrees, angular spread 0.12 rad, radial 0.04), equally often each. The reward of an
action is a bump around each mode's centre, mode heights ``HEIGHTS`` (width 0.2), zero elsewhere: the best
mode (1.0, at 120 degrees) faces the second best (0.8, at 300 degrees) across the ring, so an average of the
good actions (behaviour cloning, or a unimodal planner that weights them by advantage) lands near the centre,
off the data's support, where the true reward is 0. Each episode ends in a terminal after its one step, so the
critic's target is the reward itself.

GRALP is the project's policy, trained by the project's losses (``scripts/inprocess.py``) on a LeRobotDataset
written by the project's writer, with H = 1 and a 2-D latent (so the latent plane can be drawn) and smaller
networks than the defaults (``TOY``); stage 1 is shared by the variants of a seed, stage 2 runs with latent
CQL (the defaults) and without (``use_cql=False``), and with each critic named by ``--extra`` (``EXTRA``).
Each model acts once through ``select_action`` (planner
Gaussian -> CEM on min(Q1, Q2) -> DDIM decode), and also without CEM (the planner mean decoded: the
"Critic Ignore" ablation). An action lands in the best in-support mode when its nearest data action belongs
to the best mode and lies within ``SUPPORT_RADIUS`` of it.

Prints in how many seeds each variant lands in the best mode (the issue's goal: >= 95% with CQL, and the
no-CQL ablation visibly off support), the true reward and the distance to the data of the final actions,
and the same for an MLP behaviour-cloning baseline. Each seed's result is written to ``--results`` as JSON
(seed ``--draw-seed`` also keeps the maps the figure draws); a later run skips finished seeds.
"""

from __future__ import annotations

import argparse
import copy
import json
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
import inprocess  # noqa: E402
from sweep import git_commit, parse_acting  # noqa: E402

ANGLES = np.deg2rad([0, 60, 120, 180, 240, 300])
HEIGHTS = np.array([0.3, 0.5, 1.0, 0.4, 0.2, 0.8])
BEST = int(np.argmax(HEIGHTS))
CENTRES = np.stack([np.cos(ANGLES), np.sin(ANGLES)], axis=1)
BUMP_WIDTH, ANGULAR_STD, RADIAL_STD = 0.2, 0.12, 0.04
SUPPORT_RADIUS = 0.1
STATE_DIM = 2
#: the toy model: H = 1, a 2-D latent, networks smaller than the defaults (the task is one 2-D action)
TOY = {"horizon": 1, "planner_context": 2, "latent_dim": 2, "encoder_hidden_dim": 64, "encoder_layers": 1,
       "prior_hidden_dim": 64, "decoder_hidden_dim": 128, "film_embed_dim": 64, "critic_hidden_dim": 128,
       "planner_layers": 2, "planner_heads": 4, "planner_dim": 64}
#: ``--earlier-defaults``: the defaults before 2026-12-18 (Eq. 6 uncapped, one DDIM start), with which the
#: records of results/mechanisms/ring_bandit were made
EARLIER_DEFAULTS = {"zforce_max_norm": None, "decode_starts": 1}
VARIANTS = {"cql": {}, "no_cql": {"use_cql": False}}
#: other critics, run with --extra NAME (diagnostics of why a critic does or does not rank the modes)
EXTRA = {"cql_mean": {"cql_estimator": "mean"}, "cql_alpha0.05": {"cql_alpha": 0.05},
         "cql_hinge_value": {"cql_estimator": "hinge_value"}, "cql_T1": {"cql_temperature": 1.0},
         # mu(z) without the prior's samples, which cover every mode of the state: perturbations of z_D only, and
         # those with the proposal head's samples (docs/RESULTS.md, "Ring bandit": neither keeps the modes apart)
         "cql_local": {"cql_proposal_sources": ("perturbed",)},
         "cql_local_head": {"cql_proposal_sources": ("perturbed", "head")},
         # ... and perturbations within a mode's neighbourhood: the modes' latents lie ~0.8 apart, 0.07 wide
         "cql_local_noise0.2": {"cql_proposal_sources": ("perturbed",), "cql_noise_std": 0.2},
         "cql_local_noise0.1": {"cql_proposal_sources": ("perturbed",), "cql_noise_std": 0.1},
         "cql_local_head_noise0.2": {"cql_proposal_sources": ("perturbed", "head"), "cql_noise_std": 0.2},
         # every source, the proposals on the data's support left out of the soft maximum (critics.support_closeness;
         # results/mechanisms/ring_bandit_val_support was made by an earlier, softer version: weights 1 - d)
         "cql_support_out0.1": {"cql_support_width": 0.1}, "cql_support_out0.2": {"cql_support_width": 0.2},
         # the hinge against V(s) (cql_hinge_value above: no push on z_D, proposals pushed only while above the
         # state's value), with the proposals on the support left out
         "cql_hinge_value_support_out0.1": {"cql_estimator": "hinge_value", "cql_support_width": 0.1}}


def reward(actions: np.ndarray) -> np.ndarray:
    """The bandit's reward of actions (..., 2): the highest mode bump at each action."""
    d2 = ((actions[..., None, :] - CENTRES) ** 2).sum(-1)
    return (HEIGHTS * np.exp(-d2 / (2 * BUMP_WIDTH**2))).max(-1)


def nearest_mode(actions: np.ndarray) -> np.ndarray:
    """The ring mode whose centre is nearest each action (n, 2) -> (n,)."""
    return np.argmin(((actions[:, None] - CENTRES) ** 2).sum(-1), axis=1)


def ring_actions(per_mode: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """(actions (6 per_mode, 2), mode of each)."""
    modes = np.repeat(np.arange(len(ANGLES)), per_mode)
    theta = ANGLES[modes] + ANGULAR_STD * rng.standard_normal(len(modes))
    radius = 1.0 + RADIAL_STD * rng.standard_normal(len(modes))
    return np.stack([radius * np.cos(theta), radius * np.sin(theta)], axis=1).astype(np.float32), modes


def write_dataset(root: Path, per_mode: int, seed: int) -> None:
    from lerobot_gralp.data.layout import ACTION, OBS_STATE, Layout
    from lerobot_gralp.data.writer import Episode, reward_done_success, write_lerobot_dataset

    actions, modes = ring_actions(per_mode, np.random.default_rng(seed))
    rewards = reward(actions)
    episodes = []
    for i in np.random.default_rng(seed + 1).permutation(len(actions)):
        frames = {OBS_STATE: np.zeros((1, STATE_DIM), np.float32), ACTION: actions[i:i + 1],
                  **reward_done_success(rewards[i:i + 1], terminal_at_end=True, success=modes[i:i + 1] == BEST)}
        episodes.append(Episode(frames=frames, task="ring bandit", source_id=int(i)))
    write_lerobot_dataset(episodes, repo_id="local/ring-bandit", root=root, fps=10,
                          layout=Layout(state_dim=STATE_DIM, action_dim=2), desc="ring episodes")


def landing(action: np.ndarray, data: np.ndarray, modes: np.ndarray) -> dict:
    """Where a final action lands: true reward, distance to the data, its nearest data action's mode."""
    d = np.linalg.norm(data - action, axis=1)
    nearest = int(np.argmin(d))
    return {"action": action.tolist(), "reward": float(reward(action)), "support_distance": float(d[nearest]),
            "mode": int(modes[nearest]),
            "best_mode": bool(modes[nearest] == BEST and d[nearest] <= SUPPORT_RADIUS)}


def behaviour_cloning(data: np.ndarray, seed: int, steps: int = 500) -> np.ndarray:
    """An MLP regressing the action on the (constant) state by MSE, the plain BC baseline; its action."""
    torch.manual_seed(seed)
    net = torch.nn.Sequential(torch.nn.Linear(STATE_DIM, 64), torch.nn.ReLU(), torch.nn.Linear(64, 2))
    opt = torch.optim.Adam(net.parameters(), lr=1e-3)
    x, y = torch.zeros(len(data), STATE_DIM), torch.as_tensor(data)
    for _ in range(steps):
        loss = (net(x) - y).pow(2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        return net(torch.zeros(1, STATE_DIM))[0].numpy()


@torch.no_grad()
def act(policy, pre, post, seed: int, **acting) -> np.ndarray:
    """One chunk boundary through select_action, with acting overrides; the env-unit action."""
    trained = {k: getattr(policy.config, k) for k in acting}
    policy.set_acting(**acting)
    policy.reset()
    torch.manual_seed(seed)
    action = post(policy.select_action(pre({"observation.state": torch.zeros(1, STATE_DIM)})))
    policy.set_acting(**trained)
    return action[0].numpy()


@torch.no_grad()
def maps(policy, pre, batches, rewards: np.ndarray, modes: np.ndarray, grid: int, seed: int) -> tuple[dict, dict]:
    """For one model: (scalars, maps). The scalars check the critic on the data: the correlation of min Q at
    each episode's posterior latent with its reward, mean Q on the data and per ring mode (beside the mean
    reward per mode: how much of the modes' ranking the critic keeps), and how far the highest min Q on a
    grid over the latent plane (the data's latent range +- 1) lies above the highest on the data (> 0: the
    critic scores some latent off the data above every data latent). The maps are what the figure draws:
    data latents, min Q over the grid, the planner's Gaussian and CEM's rounds at the bandit's state."""
    from lerobot_gralp.cem import cem_refine

    c = policy.config
    w = policy._window(pre(batches.get(torch.arange(len(batches)))))
    z_data = policy.encode_window(w)[:, -1]
    state = pre({"observation.state": torch.zeros(1, STATE_DIM)})["observation.state"]
    q_data = policy.critic.q_min_candidates(state, z_data.unsqueeze(0))[0].numpy()
    lo, hi = (z_data.min(0).values - 1.0).tolist(), (z_data.max(0).values + 1.0).tolist()
    gx, gy = np.linspace(lo[0], hi[0], grid), np.linspace(lo[1], hi[1], grid)
    zz = torch.as_tensor(np.stack(np.meshgrid(gx, gy), -1).reshape(1, -1, 2), dtype=torch.float32)
    q_map = policy.critic.q_min_candidates(state, zz).view(grid, grid)
    policy.reset()
    _, means, stds = policy.plan_skill(state)
    mean, std = means[:, 0], stds[:, 0]  # the figure's planner is one Gaussian (planner_components=1)
    rounds = []

    def score(candidates):
        rounds.append(candidates[0].tolist())
        return policy.critic.q_min_candidates(state, candidates)

    torch.manual_seed(seed)
    best, _ = cem_refine(score, mean, std, c.cem_iterations, c.cem_population, c.cem_elite_fraction, c.cem_min_std)
    scalars = {"q_data_reward_corr": float(np.corrcoef(q_data, rewards)[0, 1]), "q_data_mean": float(q_data.mean()),
               "reward_mean": float(rewards.mean()), "q_grid_max_above_data": float(q_map.max()) - float(q_data.max()),
               "q_data_by_mode": [float(q_data[modes == m].mean()) for m in range(len(ANGLES))],
               "reward_by_mode": [float(rewards[modes == m].mean()) for m in range(len(ANGLES))]}
    drawn = {"z_data": z_data.tolist(), "grid_x": gx.tolist(), "grid_y": gy.tolist(), "q_map": q_map.tolist(),
             "planner_mean": mean[0].tolist(), "planner_std": std[0].tolist(), "cem_rounds": rounds[1:],
             "cem_best": best[0].tolist()}
    return scalars, drawn


def run_seed(args, seed: int, data) -> dict:
    actions = data.dataset.hf_dataset.with_format("numpy")["action"]
    actions = np.stack(actions).astype(np.float32)
    modes = nearest_mode(actions)
    toy = {**TOY, **(EARLIER_DEFAULTS if args.earlier_defaults else {})}
    row = {"seed": seed, "toy": toy, "earlier_defaults": args.earlier_defaults, "stage1": args.stage1,
           "stage2": args.stage2, "batch_size": args.batch_size, "per_mode": args.per_mode,
           "threads": torch.get_num_threads(), "git_commit": git_commit()}
    policy, pre, post = inprocess.build(data, seed, **toy, stage1_steps=args.stage1, stage2_steps=args.stage2)
    batches = inprocess.windows(policy, data)  # every episode: the dataset is loaded with eval_split 0
    gen = torch.Generator().manual_seed(seed)
    row["train_s_stage1"] = inprocess.train(policy, pre, inprocess.optimizer(policy), batches, range(args.stage1),
                                            args.batch_size, gen, name=f"seed {seed} stage 1")
    after_stage1, gen_state = copy.deepcopy(policy.state_dict()), gen.get_state()
    trained = {k: VARIANTS[k] for k in args.variants}
    for variant, overrides in {**trained, **{k: EXTRA[k] for k in args.extra}}.items():
        model, pre, post = inprocess.build(data, seed, **toy, **overrides, stage1_steps=args.stage1,
                                           stage2_steps=args.stage2)
        model.load_state_dict(after_stage1)
        gen.set_state(gen_state)
        seconds = inprocess.train(model, pre, inprocess.optimizer(model), batches,
                                  range(args.stage1, args.stage1 + args.stage2), args.batch_size, gen,
                                  name=f"seed {seed} {variant}")
        row[variant] = {"overrides": overrides, "train_s_stage2": seconds,  # the config beside ``toy``
                        "cem": landing(act(model, pre, post, seed), actions, modes),
                        "planner_mean": landing(act(model, pre, post, seed, use_cem=False), actions, modes)}
        if args.acting:  # the same model acting otherwise (``--acting``), CEM and decode as set there
            row[variant]["acting"] = {name: landing(act(model, pre, post, seed, **settings), actions, modes)
                                      for name, settings in args.acting.items()}
        scalars, drawn = maps(model, pre, batches, reward(actions), modes, args.grid, seed)
        row[variant]["critic"] = scalars
        if seed == args.draw_seed:
            row[variant]["maps"] = drawn
    row["bc"] = landing(behaviour_cloning(actions, seed), actions, modes)
    if seed == args.draw_seed:
        row["data_actions"] = actions.tolist()
    return row


def report(rows: list[dict]) -> None:
    n = len(rows)
    print(f"\nring bandit, {n} training seeds: share landing in the best in-support mode (reward 1.0), mean true "
          f"reward, median distance to the nearest data action")
    print("policy | best mode | reward | support distance")
    labels = {"cql": "GRALP (CQL)", "no_cql": "GRALP without CQL", **{k: f"GRALP {k}" for k in EXTRA}}
    acting = sorted({a for r in rows for k in labels if k in r for a in r[k].get("acting", {})})
    entries = [(labels["cql"], ("cql", "cem")), (labels["no_cql"], ("no_cql", "cem")),
               ("planner mean, no CEM (CQL)", ("cql", "planner_mean")),
               ("planner mean, no CEM (no CQL)", ("no_cql", "planner_mean")), ("behaviour cloning (MLP)", ("bc",))]
    entries += [(labels[k], (k, "cem")) for k in EXTRA]
    entries += [(f"{labels[k]}, acting {a}", (k, "acting", a)) for k in labels for a in acting]

    def pick(row: dict, path: tuple[str, ...]) -> dict | None:
        for key in path:
            row = row.get(key) if row is not None else None
        return row

    for label, path in entries:
        picks = [pick(r, path) for r in rows]
        if any(p is None for p in picks):  # not recorded for every seed (another --variants, --extra, --acting)
            continue
        best = sum(p["best_mode"] for p in picks)
        print(f"{label} | {best}/{n} ({100 * best / n:.0f}%) | {np.mean([p['reward'] for p in picks]):.2f} | "
              f"{np.median([p['support_distance'] for p in picks]):.3f}")
    print("critic on the data | corr(min Q, reward) | mean Q (mean reward) | max Q on the grid - max Q on the data")
    for key in [k for k in (*VARIANTS, *EXTRA) if all(k in r for r in rows)]:
        crit = [r[key]["critic"] for r in rows]
        print(f"{key} | {np.mean([c['q_data_reward_corr'] for c in crit]):.2f} | "
              f"{np.mean([c['q_data_mean'] for c in crit]):.2f} ({crit[0]['reward_mean']:.2f}) | "
              f"{np.mean([c['q_grid_max_above_data'] for c in crit]):+.2f}")
    keyed = [k for k in (*VARIANTS, *EXTRA) if all("q_data_by_mode" in r.get(k, {}).get("critic", {}) for r in rows)]
    if keyed:
        print("mean min Q on the data per ring mode, modes " + ", ".join(f"{h:.1f}" for h in HEIGHTS) + " high "
              "(mean reward per mode: " + ", ".join(f"{x:.2f}" for x in rows[0][keyed[0]]["critic"]["reward_by_mode"])
              + ")")
        for key in keyed:
            by_mode = np.mean([r[key]["critic"]["q_data_by_mode"] for r in rows], axis=0)
            print(f"{key} | " + ", ".join(f"{x:.2f}" for x in by_mode))
    for row in (r for r in rows if "data_actions" in r):  # the drawn seed: how far apart the modes' latents lie
        modes = nearest_mode(np.asarray(row["data_actions"]))
        for key in [k for k in (*VARIANTS, *EXTRA) if "maps" in row.get(k, {})]:
            z = np.asarray(row[key]["maps"]["z_data"])
            centres = np.stack([z[modes == m].mean(0) for m in range(len(ANGLES))])
            apart = np.sqrt(((centres[:, None] - centres[None]) ** 2).sum(-1)) + np.diag([np.inf] * len(ANGLES))
            width = np.mean([z[modes == m].std(0).mean() for m in range(len(ANGLES))])
            print(f"seed {row['seed']} {key}: data latents of neighbouring modes {apart.min(1).mean():.2f} apart "
                  f"(centre to nearest centre, mean over modes), each mode {width:.2f} wide (mean std per axis)")


def figure(rows: list[dict], path: Path, draw_seed: int) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    drawn = next(r for r in rows if r["seed"] == draw_seed)
    data = np.asarray(drawn["data_actions"])
    fig, axes = plt.subplots(2, 3, figsize=(12, 7.6))
    ax = axes[0, 0]
    ax.scatter(*data.T, s=3, c="0.7", label="data")
    for key, colour, marker, label in (("cql", "tab:green", "o", "GRALP"), ("no_cql", "tab:orange", "x", "without CQL"),
                                       ("cql_alpha0.05", "tab:blue", "^", "cql_alpha=0.05")):
        if not all(key in r for r in rows):
            continue
        pts = np.asarray([r[key]["cem"]["action"] for r in rows])
        ax.scatter(*pts.T, s=28, c=colour, marker=marker, label=f"{label} ({len(rows)} seeds)")
    if all("mode" in r["cql"].get("acting", {}) for r in rows):  # --acting mode: the decode's mode, with CQL
        pts = np.asarray([r["cql"]["acting"]["mode"]["action"] for r in rows])
        ax.scatter(*pts.T, s=28, c="tab:purple", marker="D", label=f"GRALP, decode mode ({len(rows)} seeds)")
    bc = np.asarray([r["bc"]["action"] for r in rows])
    ax.scatter(*bc.T, s=28, c="tab:red", marker="s", label="behaviour cloning")
    ax.set_title("(A) data and final actions", fontsize=10)
    ax.legend(fontsize=7, loc="lower left")
    ax = axes[0, 1]
    g = np.linspace(-1.5, 1.5, 200)
    gx, gy = np.meshgrid(g, g)
    im = ax.pcolormesh(gx, gy, reward(np.stack([gx, gy], -1)), shading="auto", cmap="viridis")
    fig.colorbar(im, ax=ax)
    ax.scatter(*data.T, s=1, c="w", alpha=0.3)
    ax.set_title("(B) reward of an action", fontsize=10)
    for col, (key, label) in enumerate((("cql", "with CQL"), ("no_cql", "without CQL"))):
        m = drawn[key]["maps"]
        z = np.asarray(m["z_data"])
        ax = axes[1, col]
        im = ax.pcolormesh(m["grid_x"], m["grid_y"], np.asarray(m["q_map"]), shading="auto", cmap="magma")
        fig.colorbar(im, ax=ax)
        ax.scatter(*z.T, s=2, c="c", alpha=0.5, label="data latents")
        ax.set_title(f"(C) min Q(s, z), {label}", fontsize=10)
        ax.legend(fontsize=7, loc="lower left")
    for ax, key in ((axes[0, 2], "cql"), (axes[1, 2], "no_cql")):
        m = drawn[key]["maps"]
        ax.contour(m["grid_x"], m["grid_y"], np.asarray(m["q_map"]), levels=12, cmap="magma", linewidths=0.6)
        ax.scatter(*np.asarray(m["z_data"]).T, s=2, c="0.6", alpha=0.5)
        for i, pop in enumerate(m["cem_rounds"]):
            ax.scatter(*np.asarray(pop).T, s=8, color=plt.cm.cool(i / max(1, len(m["cem_rounds"]) - 1)),
                       label=f"CEM round {i + 1}")
        ax.scatter(*m["planner_mean"], marker="+", s=120, c="k", label="planner mean")
        ax.scatter(*m["cem_best"], marker="*", s=160, c="tab:green" if key == "cql" else "tab:orange",
                   label="CEM's pick")
        ax.set_title(f"(D) CEM rounds, {'with' if key == 'cql' else 'without'} CQL", fontsize=10)
        ax.legend(fontsize=7, loc="lower left")
    for ax in axes.flat:
        ax.set_aspect("equal", adjustable="datalim")
    fig.suptitle(f"Ring bandit: (A) over {len(rows)} training seeds; (C), (D) in the latent plane, seed {draw_seed}",
                 fontsize=10)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    print(f"figure: {path}")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--seeds", type=int, nargs="+", default=list(range(20)))
    parser.add_argument("--per-mode", type=int, default=100, help="episodes per ring mode")
    parser.add_argument("--data-seed", type=int, default=0)
    parser.add_argument("--stage1", type=int, default=1500)
    parser.add_argument("--stage2", type=int, default=1500)
    parser.add_argument("--batch-size", type=int, default=128)
    parser.add_argument("--grid", type=int, default=60)
    parser.add_argument("--draw-seed", type=int, default=0)
    parser.add_argument("--extra", nargs="*", choices=sorted(EXTRA), default=[],
                        help="other critics to train beside the two of the figure")
    parser.add_argument("--variants", nargs="*", choices=sorted(VARIANTS), default=list(VARIANTS),
                        help="the stage-2 variants to train (default: both of the figure; none: only --extra)")
    parser.add_argument("--acting", action="append", default=[], metavar="NAME=JSON",
                        help="also act with these acting-time settings (GralpConfig fields), each trained model")
    parser.add_argument("--earlier-defaults", action="store_true",
                        help="train with the defaults before 2026-12-18 (EARLIER_DEFAULTS), as the committed records")
    parser.add_argument("--results", type=Path, required=True)
    parser.add_argument("--figure", type=Path, default=None)
    args = parser.parse_args()
    if args.figure and set(args.variants) != set(VARIANTS):
        parser.error(f"--figure draws every variant of {sorted(VARIANTS)}: train them all (drop --variants)")
    args.acting = dict(parse_acting(parser, args.acting))

    args.results.mkdir(parents=True, exist_ok=True)
    for done in args.results.glob("seed*.json"):  # a folder holds one setting: refuse to mix them
        # records without the key predate the flag, and were made when EARLIER_DEFAULTS were the defaults
        if json.loads(done.read_text()).get("earlier_defaults", True) != args.earlier_defaults:
            sys.exit(f"{done} was made {'without' if args.earlier_defaults else 'with'} --earlier-defaults: "
                     f"{'drop' if args.earlier_defaults else 'add'} the flag or use another --results")
    todo = [s for s in args.seeds if not (args.results / f"seed{s}.json").exists()]
    if todo:
        with tempfile.TemporaryDirectory() as tmp:
            write_dataset(Path(tmp) / "ring", args.per_mode, args.data_seed)
            data = inprocess.load("local/ring-bandit", str(Path(tmp) / "ring"), eval_split=0.0)
            for seed in todo:
                out = args.results / f"seed{seed}.json"
                if out.exists():  # finished meanwhile by another run of the same command
                    continue
                out.with_suffix(".tmp").write_text(json.dumps(run_seed(args, seed, data)))
                out.with_suffix(".tmp").rename(out)
                print(f"wrote {out}", flush=True)
    rows = [json.loads(p.read_text()) for p in sorted(args.results.glob("seed*.json"))]
    report(rows)
    if args.figure:
        figure(rows, args.figure, args.draw_seed)


if __name__ == "__main__":
    main()
