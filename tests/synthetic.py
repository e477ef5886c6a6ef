"""A tiny synthetic LeRobotDataset for policy tests, written by the project's own writer.

Point-mass episodes: the state moves by the action; reward 1 and a terminal on reaching the goal, else
a time-out. Small and fast; the converter tests use real simulator rollouts instead.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from lerobot_gralp.data.layout import ACTION, OBS_ENV_STATE, OBS_STATE, Layout
from lerobot_gralp.data.writer import Episode, reward_done_success, write_lerobot_dataset

STATE_DIM, ENV_DIM, ACTION_DIM = 4, 2, 2


def synthetic_episodes(n_episodes: int, seed: int = 0, max_len: int = 40) -> list[Episode]:
    rng = np.random.default_rng(seed)
    episodes = []
    for i in range(n_episodes):
        pos = rng.uniform(-1, 1, size=2)
        goal = rng.uniform(-1, 1, size=2)
        states, envs, actions, rewards = [], [], [], []
        reached = False
        for _ in range(max_len):
            act = np.clip(2.0 * (goal - pos) + 0.2 * rng.standard_normal(2), -1, 1)
            states.append(np.concatenate([pos, pos - goal]))
            envs.append(goal.copy())
            actions.append(act)
            pos = pos + 0.1 * act
            reached = bool(np.linalg.norm(pos - goal) < 0.1)
            rewards.append(float(reached))
            if reached:
                break
        frames = {
            OBS_STATE: np.asarray(states, np.float32),
            OBS_ENV_STATE: np.asarray(envs, np.float32),
            ACTION: np.asarray(actions, np.float32),
            **reward_done_success(np.asarray(rewards), terminal_at_end=reached,
                                  success=np.asarray(rewards) > 0),
        }
        episodes.append(Episode(frames=frames, task="reach the goal", source_id=i))
    return episodes


def write_synthetic_dataset(root: Path, n_episodes: int = 8, seed: int = 0, repo_id: str = "local/synthetic"):
    layout = Layout(state_dim=STATE_DIM, action_dim=ACTION_DIM, environment_state_dim=ENV_DIM)
    return write_lerobot_dataset(synthetic_episodes(n_episodes, seed), repo_id=repo_id, root=root, fps=10,
                                 layout=layout)


def optimize(policy, batches) -> list[dict]:
    """Train ``policy`` on ``batches`` as lerobot-train does (forward, backward, Adam step, ``update()``);
    the info dict of every step."""
    import torch

    opt = torch.optim.Adam(policy.get_optim_params())
    policy.train()
    infos = []
    for batch in batches:
        loss, info = policy.forward(batch)
        opt.zero_grad()
        loss.backward()
        opt.step()
        policy.update()
        infos.append(info)
    return infos
