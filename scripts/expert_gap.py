#!/usr/bin/env python
"""Where does a policy trained on scripted RoboSuite demos part from the scripted expert?

    # roll a saved policy out and compare each action with the clean expert's action at the same state
    python scripts/expert_gap.py policy CKPT --task Lift --episodes 3 [--acting '{"use_cem": false}']
    # the dataset side: mean vertical and gripper actions, closing and still shares by height above the object
    python scripts/expert_gap.py data --repo-id local/lift-noisy --root runs/noisy/lift-noisy

``policy``: CKPT is a folder with the policy and its processors (``lerobot-train``'s
``checkpoints/*/pretrained_model`` or ``scripts/sweep.py --save DIR``'s ``DIR/NAME``). The noise-free
scripted expert (``lerobot_gralp.data.scripted``) shadows the rollout: at every step it sees the state the
policy reached and its phase machine advances as if it were acting, but the policy's action is the one
executed. Printed per episode: success, length, closest gripper-object distance, the steps the expert spent
in each phase, per action dimension the mean (bias) and RMS of policy action - expert action, in
env action units ([-1, 1]; OSC_POSE: 1 = a 5 cm / 0.5 rad step), and where the object ended (its highest lift;
its distance from the gripper; PickPlaceCan: its distance from its quadrant's centre, its height above the bin
and whether RoboSuite counts it in its quadrant), which tells a failed grasp from a failed set-down or release,
and per phase of the expert the steps on which the policy's action closes the gripper beside those on which the
expert's does (a policy that holds on through the expert's release and retreat, or opens during its carry).
Env and torch are seeded per episode (env seed ``--seed`` + i), so ``--episodes 1 --seed S`` replays episode S of
a longer run. ``--acting`` sets acting-time GralpConfig fields (CEM, ``decode_starts``; ``GralpPolicy.set_acting``)
before the rollout; ``--trace K`` also prints every K-th step (phase, distance, policy and expert actions).
``--chains``: at every chunk boundary, the
share of the decode's ``decode_starts`` DDIM chains (``CDAE.decode_chains``, before their mean) whose first
action closes the gripper, per episode split by whether the expert closes it there (and on traced steps).

``data``: frames with the gripper within 3 cm of the object horizontally, binned by its height above the
object; per bin and by whether the episode succeeded, the number of frames, the mean z and gripper
actions, the share of frames that close the gripper (action > 0) and the share that hold the arm still
with the gripper open (all six arm actions exactly 0: a noise-free ``--varied`` pause). The object position is read
from ``observation.environment_state`` where ``lerobot_gralp.data.layout.ROBOSUITE_OBJECT_POS_DIMS`` puts it for
the task its size belongs to (Lift's cube, PickPlaceCan's can). Then how many episodes pause in the 8 steps
before their release, and on how many frames the arm is still while it holds the object (``release_pauses``).
"""

from __future__ import annotations

import argparse
import json

import numpy as np
import torch

from lerobot_gralp.data.scripted import EXPERTS, make_expert
from lerobot_gralp.protocol import VALIDATION_SEED

HEIGHT_BINS = (-1.0, 0.02, 0.05, 0.10, 1.0)  # metres of gripper height above the object


def policy_gap(args) -> None:
    from lerobot.envs.utils import preprocess_observation
    from lerobot.policies.factory import make_pre_post_processors

    from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv
    from lerobot_gralp.modeling_gralp import GralpPolicy

    policy = GralpPolicy.from_pretrained(args.checkpoint)
    policy.eval()
    policy.set_acting(**json.loads(args.acting))
    pre, post = make_pre_post_processors(policy.config, pretrained_path=args.checkpoint)
    env = RobosuiteGymEnv(task=args.task, episode_length=args.episode_length)
    expert = make_expert(args.task)
    gaps = []
    for ep in range(args.episodes):
        torch.manual_seed(args.seed + ep)  # per episode, so that `--episodes 1 --seed S` replays episode S alone
        obs, _ = env.reset(seed=args.seed + ep)
        policy.reset()
        expert.reset()
        done, info, episode_gaps, distances, phases, heights, closes = False, {}, [], [], [], [], []
        closing = {True: [], False: []}  # expert closes at the boundary -> shares of the chains that close
        while not done:
            raw = env.raw_observation
            expert_action = expert.act(raw, env.robosuite_env)
            phases.append(expert.phase)
            distances.append(float(np.linalg.norm(raw[expert.OBJECT_KEY] - raw["robot0_eef_pos"])))
            heights.append(float(raw[expert.OBJECT_KEY][2]))
            batch = pre(preprocess_observation(obs))  # env keys -> policy keys, as lerobot-eval maps them
            boundary = not policy._queue  # select_action plans when its action queue is empty
            with torch.no_grad():
                action = post(policy.select_action(batch))[0].numpy()
            chains = ""
            if args.chains and boundary:  # decode the chosen skill's chains: one env, the gripper last (RoboSuite)
                with torch.no_grad():
                    first = policy.cdae.decode_chains(policy.acting_state(batch), policy._last_z)[0, :, 0]
                    share = float((post(first)[:, -1] > 0).float().mean())
                closing[bool(expert_action[-1] > 0)].append(share)
                chains = f"  chains closing {share:.0%}"
            episode_gaps.append(np.clip(action, -1, 1) - expert_action)
            closes.append((bool(action[-1] > 0), bool(expert_action[-1] > 0)))  # the gripper reads only the sign
            if args.trace and (len(episode_gaps) - 1) % args.trace == 0:
                print(f"    step {len(episode_gaps) - 1:3d} {expert.phase:>8} {distances[-1]:.3f} m  policy "
                      f"{_vector(np.clip(action, -1, 1))}  expert {_vector(expert_action)}{chains}")
            obs, _, terminated, truncated, info = env.step(action)
            done = terminated or truncated
        gap = np.asarray(episode_gaps)
        gaps.append(gap)
        steps = {phase: phases.count(phase) for phase in expert.phases if phase in phases}
        print(f"episode {ep} (seed {args.seed + ep}): success {bool(info.get('is_success'))}, {len(gap)} steps, "
              f"closest {min(distances):.3f} m, expert phases {steps}")
        print(f"    {_bias_rms(gap)}")
        heights.append(float(env.raw_observation[expert.OBJECT_KEY][2]))  # the final state too
        print(f"    {_object_end(args.task, env, heights)}")
        print(f"    {_closes_by_phase(expert.phases, phases, closes)}")
        if args.chains:
            print("    chains closing the gripper at the boundaries where the expert "
                  + "; ".join(f"{'closes' if c else 'opens'}: {_share_summary(closing[c])}" for c in (True, False)))
    env.close()
    gap = np.concatenate(gaps)
    print(f"all {len(gap)} steps: {_bias_rms(gap)}")


RELEASE_WINDOW = 8  # steps before a release in which a pause counts (``release_pauses``)


def release_pauses(action: np.ndarray, episode: np.ndarray,
                   window: int = RELEASE_WINDOW) -> tuple[int, int, int, int]:
    """(episodes with a release, those with a pause in the ``window`` steps before it, arm-still frames while
    holding, frames holding). An episode's release is its first opening action (gripper < 0) after its first
    closing one (> 0); it holds from that close up to the release; a pause is a frame whose six arm actions are
    exactly 0 (a noise-free ``--varied`` pause)."""
    still = np.all(action[:, :6] == 0, axis=1)
    releases = paused = still_holding = holding = 0
    for e in np.unique(episode):
        frames = np.nonzero(episode == e)[0]
        gripper = action[frames, 6]
        closes = np.nonzero(gripper > 0)[0]
        if not len(closes):
            continue
        opens = np.nonzero(gripper[closes[0]:] < 0)[0]
        if not len(opens):
            continue
        release = closes[0] + opens[0]
        releases += 1
        paused += bool(still[frames[max(closes[0], release - window):release]].any())
        still_holding += int(still[frames[closes[0]:release]].sum())
        holding += release - closes[0]
    return releases, paused, still_holding, holding


def data_profile(args) -> None:
    from lerobot.datasets import LeRobotDataset

    from lerobot_gralp.data.layout import ROBOSUITE_OBJECT_DIMS, ROBOSUITE_OBJECT_POS_DIMS

    dataset = LeRobotDataset(args.repo_id, root=args.root)
    table = dataset.hf_dataset.with_format("numpy")[:]
    for key in ("observation.state", "observation.environment_state", "next.success"):
        if key not in table:
            raise SystemExit(f"{args.root}: the dataset has no '{key}' feature (gralp-collect writes it)")
    state, env_state = table["observation.state"], table["observation.environment_state"]
    action, episode = table["action"], table["episode_index"]
    success = table["next.success"].astype(bool).reshape(-1)
    succeeded = np.zeros(int(episode.max()) + 1, dtype=bool)
    np.logical_or.at(succeeded, episode, success)
    frame_succeeded = succeeded[episode]
    tasks = [task for task, dims in ROBOSUITE_OBJECT_DIMS.items() if dims == env_state.shape[1]]
    if len(tasks) != 1:
        raise SystemExit(f"{args.root}: 'observation.environment_state' has {env_state.shape[1]} dims; the RoboSuite "
                         f"layouts have {ROBOSUITE_OBJECT_DIMS}")
    obj = env_state[:, ROBOSUITE_OBJECT_POS_DIMS[tasks[0]]]
    height = state[:, 2] - obj[:, 2]
    aligned = np.linalg.norm(state[:, :2] - obj[:, :2], axis=1) < 0.03
    print(f"{len(action)} frames, {len(succeeded)} episodes, {succeeded.sum()} successful; frames with the "
          f"gripper within 3 cm of the object horizontally:")
    still = np.all(action[:, :6] == 0, axis=1)  # a pause: the arm's action exactly zero
    print(f"{'height above object':>22} | {'episode':>9} | {'frames':>6} | {'mean a_z':>8} | {'mean gripper':>12} | "
          f"{'closing':>7} | {'still, open':>11}")
    for lo, hi in zip(HEIGHT_BINS[:-1], HEIGHT_BINS[1:], strict=True):
        for outcome in (False, True):
            mask = aligned & (height >= lo) & (height < hi) & (frame_succeeded == outcome)
            if mask.any():
                closing, still_open = (action[mask, 6] > 0).mean(), (still[mask] & (action[mask, 6] < 0)).mean()
                print(f"{f'[{lo:+.2f}, {hi:+.2f}) m':>22} | {'success' if outcome else 'failure':>9} | "
                      f"{mask.sum():>6} | {action[mask, 2].mean():>+8.3f} | {action[mask, 6].mean():>+12.2f} | "
                      f"{closing:>7.0%} | {still_open:>11.0%}")
    releases, paused, still_holding, holding = release_pauses(action, episode)
    print(f"releases: {releases} episodes open the gripper after closing it, {paused} of them after a pause in the "
          f"{RELEASE_WINDOW} steps before (the arm's action exactly 0); the arm is still on {still_holding} of the "
          f"{holding} frames between an episode's first close and its release")


def _object_end(task: str, env, heights: list[float]) -> str:
    """Where the object went: its highest lift above where it started and, at the episode's end, its distance
    from the gripper and (PickPlaceCan) its place against the success test, which needs the can inside its
    quadrant of bin 2 below 10 cm above the bin's base with the gripper more than about 4.2 cm away
    (``1 - tanh(10 d) < 0.6``)."""
    raw = env.raw_observation
    pos = raw[EXPERTS[task].OBJECT_KEY]
    line = (f"object: lifted {100 * (max(heights) - heights[0]):.1f} cm at most; at the end "
            f"{np.linalg.norm(pos - raw['robot0_eef_pos']):.3f} m from the gripper")
    if task == "PickPlaceCan":
        sim = env.robosuite_env
        target = np.asarray(sim.target_bin_placements[sim.object_id][:2])
        line += (f", {100 * np.linalg.norm(pos[:2] - target):.1f} cm from its quadrant's centre, "
                 f"{100 * (pos[2] - sim.bin2_pos[2]):.1f} cm above bin 2's base, "
                 f"in its quadrant {not sim.not_in_bin(pos, sim.object_id)}")
    return line


def _vector(v: np.ndarray) -> str:
    return "[" + " ".join(f"{x:+.2f}" for x in v) + "]"


def _closes_by_phase(order: tuple[str, ...], phases: list[str], closes: list[tuple[bool, bool]]) -> str:
    """'policy closes the gripper, per expert phase: above 0/40 (expert 0), ...': per phase the shadowing expert
    was in after each step's ``act`` (phases never reached left out), the steps on which the policy's action closes
    the gripper out of the steps in that phase, and in brackets on how many of them the expert's own action closes
    it (the step on which it enters a phase still carries the previous phase's action: ``lower`` -> ``release``
    closes, so a policy that copies the expert reads ``release 1/5 (expert 1)``)."""
    counts = []
    for phase in (phase for phase in order if phase in phases):
        here = [c for p, c in zip(phases, closes, strict=True) if p == phase]
        counts.append(f"{phase} {sum(policy for policy, _ in here)}/{len(here)} (expert {sum(e for _, e in here)})")
    return "policy closes the gripper, per expert phase: " + ", ".join(counts)


def _share_summary(shares: list[float]) -> str:
    """'mean (min-max) over n boundaries' of per-boundary shares."""
    if not shares:
        return "no boundaries"
    return f"{np.mean(shares):.0%} ({min(shares):.0%}-{max(shares):.0%}) over {len(shares)} boundaries"


def _bias_rms(gap: np.ndarray) -> str:
    """Per action dimension: mean (signed) and RMS of (steps, A) gaps."""
    rms = " ".join(f"{v: .2f}" for v in np.sqrt((gap ** 2).mean(0)))
    return f"bias {_vector(gap.mean(0))}  rms [{rms}]"


def main() -> None:
    import lerobot_policy_gralp  # noqa: F401  (registers --policy.type=gralp)

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="mode", required=True)
    p = sub.add_parser("policy", help="roll a saved policy out beside the clean scripted expert")
    p.add_argument("checkpoint")
    p.add_argument("--task", default="Lift", choices=["Lift", "PickPlaceCan"])
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--seed", type=int, default=VALIDATION_SEED,
                   help=f"first env seed (default {VALIDATION_SEED}: the validation seeds, lerobot_gralp.protocol)")
    p.add_argument("--acting", default="{}", help="JSON acting-time GralpConfig overrides")
    p.add_argument("--episode-length", type=int, help="steps before a time-out (default: the task's)")
    p.add_argument("--trace", type=int, default=0, metavar="K",
                   help="also print every K-th step: expert phase, gripper-object distance, both actions")
    p.add_argument("--chains", action="store_true",
                   help="at every chunk boundary, the share of the decode's chains whose first action closes "
                        "the gripper")
    d = sub.add_parser("data", help="vertical actions near the object, by episode outcome")
    d.add_argument("--repo-id", required=True)
    d.add_argument("--root", required=True)
    args = parser.parse_args()
    policy_gap(args) if args.mode == "policy" else data_profile(args)


if __name__ == "__main__":
    main()
