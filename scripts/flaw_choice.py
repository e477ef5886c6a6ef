"""What a trained GRALP model does at the flawed demos' choice (``gralp-collect --early-close 1``).

In every episode of ``lift-flawed`` the first grasp attempt closes 5 cm above the cube, and the retry's descent
passes close to that state open. For each episode this takes the chunk that starts at the first closing step
(the flaw, ``z_close``: its posterior latent) and the chunk of the retry that starts at the state nearest to it
(``z_down``), and prints, at the flaw's state s:

* min Q(s, z_close) and min Q(s, z_down): does the critic rank the descent above the flaw?
* the share of the decode's chains that close the gripper in the chunk's first 4 steps, decoded from s with
  each latent: does the decoder follow the latent's choice?
* the same two numbers for the latent CEM picks at s (as at acting time, from the planner's proposal);
* |z_close - z_down|, beside the median distance between the posterior latents of two random chunks of the
  episodes (``z scale``): are the two chunks' latents apart?

A diagnosis on the episodes the checkpoint did not train on (``gralp-diagnose``'s rule,
``diagnostics.held_out_episodes``), unless ``--episodes`` names others:

    python scripts/flaw_choice.py runs/models/lift_flawed_test/defaults/seed0 \
        --repo-id local/lift-flawed --root runs/bench_data/lift-flawed
"""

from __future__ import annotations

import argparse

import numpy as np
import torch


def main() -> None:
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gralp import diagnostics
    from lerobot_gralp.modeling_gralp import GralpPolicy
    from lerobot_gralp.planner import plan_components
    from lerobot_gralp.traced import CriticCEM
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoint")
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--episodes", type=int, nargs="*", default=None,
                        help="episode indices (default: those the checkpoint did not train on)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    torch.manual_seed(args.seed)

    policy = GralpPolicy.from_pretrained(args.checkpoint)
    policy.eval()
    pre, _ = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    windows = InMemoryWindows(dataset, policy_delta_indices(policy.config, dataset))
    c = policy.config
    if args.episodes:
        episodes = args.episodes
    else:
        episodes, _, how = diagnostics.held_out_episodes(
            diagnostics.training_record(args.checkpoint), args.repo_id, args.root, list(dataset.meta.episodes["tasks"]))
        print(f"episodes: {how}")
    cem = CriticCEM(policy.critic, c)  # CEM as at acting time
    action = windows.columns["action"].numpy()
    state = np.concatenate([windows.columns[k].numpy() for k in c.state_keys], axis=1)
    scale = state.std(axis=0) + 1e-2  # state distances in units of each feature's spread
    offset = (c.planner_context - 1) * c.horizon  # the window's current segment starts at its frame

    def values(frames: list[int]) -> dict:
        batch = pre(windows.get(torch.tensor(frames)))
        with torch.no_grad():
            w = policy._window(batch)
            z = policy.encode_window(w)
            plan = plan_components(policy.plan_over_window(w, z))
        return {"s": w.boundary[:, -2], "z": z[:, -1], "plan": tuple(x[:, -1] for x in plan)}

    def closing_share(s: torch.Tensor, z: torch.Tensor) -> float:
        chains = policy.cdae.decode_chains(s, z)  # (1, M, H, A), normalised units: the gripper's sign is kept
        return float((chains[0, :, :4, -1].mean(dim=1) > 0).float().mean())

    frames = torch.cat([torch.arange(int(windows.ep_start[e]), int(windows.ep_end[e])) for e in episodes])
    z_all = values(frames.tolist())["z"]
    pairs = torch.randint(0, len(z_all), (2, 2000), generator=torch.Generator().manual_seed(args.seed))
    z_scale = float((z_all[pairs[0]] - z_all[pairs[1]]).norm(dim=-1).median())
    print(f"z scale (median distance between two chunks' latents): {z_scale:.2f}")
    print(f"{'episode':>7} {'flaw':>5} {'retry':>5} {'dist':>5} {'|dz|':>5} | {'Q close':>7} {'Q down':>7} | "
          f"{'dec close':>9} {'dec down':>8} | {'Q cem':>6} {'dec cem':>7}")
    rows = []
    for ep in episodes:
        start, end = int(windows.ep_start[ep]), int(windows.ep_end[ep])
        closing = action[start:end, 6] > 0
        rises = np.flatnonzero(np.diff(closing.astype(int)) == 1) + 1
        if len(rises) < 2:
            print(f"{ep:>7} has {len(rises)} closing runs, not a flawed episode: skipped")
            continue
        flaw = start + int(rises[0])
        reopened = flaw + int(np.flatnonzero(~closing[rises[0]:])[0])
        retry_frames = np.arange(reopened, start + int(rises[1]))
        dist = np.linalg.norm((state[retry_frames] - state[flaw]) / scale, axis=1)
        retry = int(retry_frames[dist.argmin()])
        v = values([flaw, retry])
        raw = windows.get(torch.tensor([flaw]))["action"][0, offset]
        assert torch.equal(raw, torch.as_tensor(action[flaw])), "the window's current segment must start at its frame"
        s = v["s"][:1]
        z_close, z_down = v["z"][:1], v["z"][1:]
        with torch.no_grad():
            q_close = float(policy.critic.q_min(s, z_close))
            q_down = float(policy.critic.q_min(s, z_down))
            z_cem = cem(s, *(x[:1] for x in v["plan"]))
            row = (q_close, q_down, closing_share(s, z_close), closing_share(s, z_down),
                   float(policy.critic.q_min(s, z_cem)), closing_share(s, z_cem))
        rows.append(row)
        dz = float((z_close - z_down).norm())
        print(f"{ep:>7} {flaw - start:>5} {retry - start:>5} {dist.min():>5.2f} {dz:>5.2f} | "
              f"{row[0]:>7.3f} {row[1]:>7.3f} | {row[2]:>9.0%} {row[3]:>8.0%} | {row[4]:>6.3f} {row[5]:>7.0%}")
    if rows:
        m = np.mean(rows, axis=0)
        print(f"{'mean':>7} {'':>5} {'':>5} {'':>5} {'':>5} | {m[0]:>7.3f} {m[1]:>7.3f} | {m[2]:>9.0%} {m[3]:>8.0%} | "
              f"{m[4]:>6.3f} {m[5]:>7.0%}")
        print(f"Q ranks the descent above the flaw in {sum(r[1] > r[0] for r in rows)} of {len(rows)} episodes")


if __name__ == "__main__":
    main()
