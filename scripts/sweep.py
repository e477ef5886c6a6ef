#!/usr/bin/env python
"""Compare GRALP variants side by side on one dataset: same data, seeds, steps and eval episodes.

    python scripts/sweep.py --repo-id local/lift --root DATA --task Lift \\
        --variant base='{}' --variant mean_cql='{"cql_estimator": "mean"}' \\
        --stage1 800 --stage2 600 --eval-episodes 10

Each variant trains both stages in this process from in-memory windows (``lerobot_gralp.windows``: the same
windows as LeRobotDataset, ~10x faster to draw on a CPU; ``lerobot-train`` itself is not used), then reports
the CDAE reconstruction errors (``lerobot_gralp.diagnostics``), the critic's values and, with
``--eval-episodes > 0``, the success rate in ``RobosuiteGymEnv`` over seeds 100000, 100001, ... (env and
torch seeded per episode, so a row does not depend on the rows before it, and ``--load`` repeats it)
Variant values are JSON dicts of GralpConfig overrides on top of ``--base`` (also JSON). ``--acting``
overrides change only how a trained model acts (CEM, ``decode_starts``), so they share its training.

Runs are bitwise reproducible for a given torch thread count (``OMP_NUM_THREADS``; each row records
``threads``). Another thread count reorders floating-point sums, and two otherwise identical runs drift
apart within a few hundred steps, which moves the success rate about as much as another seed would.
"""

from __future__ import annotations

import argparse
import json
import time

import numpy as np
import torch


def train(name: str, policy, pre, windows, args) -> tuple[dict, float]:
    """Both stages, as lerobot-train runs them; returns the last logged values and the seconds taken."""
    optimizer = torch.optim.Adam(policy.get_optim_params())
    data_gen = torch.Generator().manual_seed(args.seed)
    start = time.perf_counter()
    policy.train()
    last = {}
    for step in range(args.stage1 + args.stage2):
        loss, info = policy.forward(pre(windows.sample(args.batch_size, data_gen)))
        optimizer.zero_grad()
        loss.backward()
        torch.nn.utils.clip_grad_norm_(policy.parameters(), policy.config.grad_clip_norm)
        optimizer.step()
        policy.update()
        last.update(info)
        if args.log_every and (step + 1) % args.log_every == 0:
            shown = {k: round(v, 3) for k, v in info.items() if k in args.log_keys}
            print(f"[{name}] step {step + 1} {time.perf_counter() - start:.0f}s {shown}", flush=True)
    return last, time.perf_counter() - start


def train_variant(name: str, overrides: dict, args, meta):
    from lerobot.datasets import LeRobotDataset
    from lerobot.policies.factory import make_policy, make_policy_config, make_pre_post_processors

    from lerobot_gralp import diagnostics
    from lerobot_gralp.configuration_gralp import ACTING_FIELDS
    from lerobot_gralp.modeling_gralp import GralpPolicy
    from lerobot_gralp.windows import InMemoryWindows, policy_delta_indices

    if args.load:  # a variant saved by an earlier --save: evaluate it again, e.g. with other --acting
        path = f"{args.load}/{name}"
        policy = GralpPolicy.from_pretrained(path)
        cfg = policy.config
        pre, post = make_pre_post_processors(cfg, pretrained_path=path)
    else:
        torch.manual_seed(args.seed)
        cfg = make_policy_config("gralp", device="cpu", push_to_hub=False, stage1_steps=args.stage1,
                                 stage2_steps=args.stage2, **overrides)
        policy = make_policy(cfg, ds_meta=meta)
        pre, post = make_pre_post_processors(cfg, dataset_stats=meta.stats)
    dataset = LeRobotDataset(args.repo_id, root=args.root)
    windows = InMemoryWindows(dataset, policy_delta_indices(cfg, dataset))
    held_out = pre(windows.sample(256, torch.Generator().manual_seed(12345)))
    last, train_s = {}, float("nan")
    if not args.load:
        last, train_s = train(name, policy, pre, windows, args)
    policy.eval()
    if args.save:
        out = f"{args.save}/{name}"
        for part in (policy, pre, post):  # the folder layout lerobot-eval --policy.path reads
            part.save_pretrained(out)
        print(f"[{name}] saved to {out}", flush=True)
    rows = []
    trained = {key: getattr(cfg, key) for key in ACTING_FIELDS}
    for acting_name, acting in args.acting:
        policy.set_acting(**{**trained, **acting})
        row = {"variant": f"{name}+{acting_name}" if acting_name else name, "train_s": train_s,
               "threads": torch.get_num_threads()}
        row.update(diagnostics.reconstruction_errors(policy, held_out))
        row.update(diagnostics.critic_summary(policy, held_out))
        row["td_loss"] = last.get("td_loss", float("nan"))
        if args.eval_episodes > 0:
            row.update(evaluate(policy, pre, post, args))
        rows.append(row)
    return rows


@torch.no_grad()
def evaluate(policy, pre, post, args) -> dict:
    from lerobot.envs.utils import preprocess_observation

    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

    env = RobosuiteGymEnv(task=args.task)
    successes, lengths = [], []
    for ep in range(args.eval_episodes):
        obs, _ = env.reset(seed=100_000 + ep)
        torch.manual_seed(100_000 + ep)  # CEM's draws: the same per episode whatever ran before
        policy.reset()
        done, steps, info = False, 0, {}
        while not done:
            batch = pre(preprocess_observation(obs))  # env keys -> policy keys, as lerobot-eval maps them
            action = post(policy.select_action(batch))[0].numpy()
            obs, _, terminated, truncated, info = env.step(action)
            steps += 1
            done = terminated or truncated
        successes.append(bool(info.get("is_success", False)))
        lengths.append(steps)
    env.close()
    return {"success": float(np.mean(successes)), "mean_len": float(np.mean(lengths))}


def main() -> None:
    from lerobot.datasets import LeRobotDatasetMetadata

    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)
    from lerobot_gralp.configuration_gralp import ACTING_FIELDS

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repo-id", required=True)
    parser.add_argument("--root", required=True)
    parser.add_argument("--task", default="Lift", help="RoboSuite task for the success rate")
    parser.add_argument("--variant", action="append", default=[], metavar="NAME=JSON",
                        help="a named set of GralpConfig overrides (repeatable)")
    parser.add_argument("--acting", action="append", default=[], metavar="NAME=JSON",
                        help="acting-time overrides (use_cem, cem_*, decode_starts) evaluated on every trained "
                             "variant besides its own config, as row VARIANT+NAME (repeatable)")
    parser.add_argument("--base", default="{}", help="JSON overrides shared by all variants")
    parser.add_argument("--stage1", type=int, default=800)
    parser.add_argument("--stage2", type=int, default=600)
    parser.add_argument("--batch-size", type=int, default=64)
    parser.add_argument("--eval-episodes", type=int, default=10)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--log-every", type=int, default=200)
    parser.add_argument("--log-keys", nargs="*", default=["diffusion_loss", "kl", "td_loss", "cql_gap", "q_mean",
                                                          "target_mean", "planner_loss"])
    parser.add_argument("--json", help="also write the rows to this file")
    parser.add_argument("--save", metavar="DIR", help="save each trained variant (policy and processors) to "
                                                       "DIR/NAME, a folder lerobot-eval --policy.path accepts")
    parser.add_argument("--load", metavar="DIR", help="instead of training, load each --variant NAME from DIR/NAME "
                                                       "(saved by --save; the variant's JSON is then ignored)")
    args = parser.parse_args()

    base = json.loads(args.base)
    variants = [v.split("=", 1) for v in args.variant] or [["base", "{}"]]
    meta = LeRobotDatasetMetadata(args.repo_id, root=args.root)
    acting = [v.split("=", 1) for v in args.acting]
    args.acting = [["", {}]] + [[name, json.loads(spec)] for name, spec in acting]
    for name, overrides in args.acting:
        if unknown := sorted(set(overrides) - ACTING_FIELDS):
            parser.error(f"--acting {name} sets {unknown}, not acting-time fields; use one of "
                         f"{sorted(ACTING_FIELDS)} (train-time fields go in --variant)")
    rows = [row for name, spec in variants for row in train_variant(name, {**base, **json.loads(spec)}, args, meta)]

    cols = [c for c in ("variant", "mse_posterior", "mse_prior", "mse_shuffled", "offset_posterior",
                        "mse_zero_start", "action_variance", "q_dataset", "q_perturbed", "v", "td_loss", "success",
                        "mean_len", "train_s") if c in rows[0]]
    print("\n" + " | ".join(f"{c:>14}" for c in cols))
    for row in rows:
        print(" | ".join(f"{row[c]:>14.4f}" if isinstance(row[c], float) else f"{row[c]:>14}" for c in cols))
    if args.json:
        with open(args.json, "w") as f:
            json.dump(rows, f, indent=2)


if __name__ == "__main__":
    main()
