"""``gralp-collect metaworld``: MetaWorld's scripted experts, recorded through LeRobot's own MetaWorld env.

    gralp-collect metaworld --task push-v3 --episodes 50 --root OUT --repo-id local/mw-push \\
        [--seed 0] [--noise STD] [--keep-failures] [--image-size 128] [--horizon 500]

Needs MetaWorld (``pip install 'lerobot-policy-gralp[metaworld]'``, which pins ``metaworld==3.0.0`` as LeRobot's
``metaworld`` extra does) and headless rendering (``MUJOCO_GL=egl``).

The env is LeRobot's ``lerobot.envs.metaworld.MetaworldEnv`` with ``obs_type="pixels_agent_pos"`` and its defaults
(``corner2`` camera, 480x480 frames, object and goal positions drawn from ``reset(seed=...)``), the env that
``lerobot-eval --env.type=metaworld --env.task=TASK`` builds, so a policy trained on this data is evaluated on
exactly the observations it was trained on. The expert is the env's own ``expert_policy`` (from
``metaworld.policies``), which reads MetaWorld's full 39-dim observation; LeRobot's env keeps only ``agent_pos``
of it, so the collector reads the full one from the MetaWorld env inside (:class:`_FullObservation`). Gaussian
noise (``--noise``, std) is added to every expert action, which is then clipped to [-1, 1].

Layout (:func:`lerobot_gralp.data.layout.metaworld_layout`): ``observation.state`` = ``agent_pos`` (4),
``observation.image`` = the camera frame, ``action`` (4), ``next.reward`` = MetaWorld's dense reward (0 to 10),
``next.success`` = its ``success`` flag. Frames are stored resized to ``--image-size`` (default 128x128: decoding
480x480 video for every frame of a training window is too slow for a CPU) by :func:`lerobot_gralp.vision.resize`,
the function GRALP's ``resize_shape`` applies to the env's 480x480 frames when acting: train GRALP on this data
with ``--policy.resize_shape=[128,128]`` (and a ``crop_shape`` within it). ``--image-size 480`` stores the frames
as rendered.

An episode ends at the first success (``next.done`` True there: LeRobot's env terminates on success) or after
``--horizon`` steps (default 500, LeRobot's evaluation limit, ``next.done`` False). Attempt ``i`` is seeded
``seed + i`` (the env's reset and the action noise); failed attempts are dropped and retried with the next seed
(at most ``--max-attempts``, default 10 N) unless ``--keep-failures`` keeps every attempt (then exactly N). Pick
evaluation seeds (``lerobot-eval --seed``) outside the range the data used. fps 80 (the env's ``render_fps``).
The seeds, success flags and the attempt success rate go to ``meta/gralp.json``.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Iterator

import numpy as np

from .collect import CollectionStats, add_attempt_arguments, attempt_budget, check_shortfall
from .layout import ACTION, METAWORLD_CAMERA, OBS_IMAGE, OBS_STATE, metaworld_layout
from .writer import DataError, DatasetSummary, Episode, check_target, reward_done_success, write_lerobot_dataset

SOURCE = "gralp-collect metaworld"
FPS = 80  # lerobot.envs.metaworld.MetaworldEnv.metadata["render_fps"]
RENDER_SIZE = 480  # LeRobot's MetaworldEnv default frame size, what lerobot-eval feeds a policy
MAX_PATH_LENGTH = 500  # MetaWorld's episode limit (lerobot-eval's max steps for this env)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--task", required=True, help="MetaWorld task, e.g. reach-v3, push-v3, pick-place-v3")
    parser.add_argument("--episodes", type=int, required=True, help="number of episodes to write")
    parser.add_argument("--seed", type=int, default=0, help="seed of the first attempt (attempt i: seed + i)")
    parser.add_argument("--noise", type=float, default=0.0, metavar="STD",
                        help="std of Gaussian noise on every expert action, before clipping (default 0: clean)")
    add_attempt_arguments(parser)
    parser.add_argument("--image-size", type=int, default=128, metavar="PX",
                        help=f"stored frame size, PX x PX (default 128; {RENDER_SIZE} keeps the rendered frames)")
    parser.add_argument("--horizon", type=int, default=MAX_PATH_LENGTH,
                        help=f"episode step limit (default {MAX_PATH_LENGTH}, lerobot-eval's for this env)")


class _FullObservation:
    """Stands in for the MetaWorld env inside LeRobot's ``MetaworldEnv`` and keeps the full 39-dim observation of
    the last ``reset`` / ``step`` (what the scripted expert reads); everything else is the MetaWorld env's."""

    def __init__(self, env):
        self._env = env
        self.last: np.ndarray | None = None

    def reset(self, *args, **kwargs):
        obs, info = self._env.reset(*args, **kwargs)
        self.last = obs
        return obs, info

    def step(self, action):
        out = self._env.step(action)
        self.last = out[0]
        return out

    def __getattr__(self, name):
        return getattr(self._env, name)


def make_env(task: str):
    """LeRobot's ``MetaworldEnv`` for ``task`` as ``lerobot-eval --env.type=metaworld`` makes it, with the full
    observation kept for the expert. Raises :class:`DataError` for an unknown task or without MetaWorld."""
    from ..envs.rendering import ensure_mujoco_gl

    try:
        ensure_mujoco_gl()  # before mujoco is imported: a headless backend when there is no display
    except RuntimeError as err:
        raise DataError(f"gralp-collect metaworld renders its camera: {err}") from None
    try:
        from lerobot.envs.metaworld import TASK_DESCRIPTIONS, MetaworldEnv
    except ImportError as err:
        raise DataError(f"gralp-collect metaworld needs MetaWorld ({err}): pip install "
                        "'lerobot-policy-gralp[metaworld]' (metaworld==3.0.0, as LeRobot's metaworld extra)") from None
    name = task.removeprefix("metaworld-")
    if name not in TASK_DESCRIPTIONS:
        raise DataError(f"--task {task!r} is not a MetaWorld task of LeRobot's env; e.g. "
                        f"{', '.join(t for t in TASK_DESCRIPTIONS if t in ('reach-v3', 'push-v3', 'pick-place-v3'))}")
    env = MetaworldEnv(name, obs_type="pixels_agent_pos")
    env._ensure_env()  # LeRobot's env builds the MetaWorld one lazily; build it now to wrap it
    env._env = _FullObservation(env._env)
    return env


def to_stored_frame(pixels: np.ndarray, size: int) -> np.ndarray:
    """A rendered (H, W, 3) uint8 frame as stored: resized to (size, size) by :func:`lerobot_gralp.vision.resize`
    (on [0, 1] floats, as the policy resizes the env's frames), back to uint8."""
    import torch

    from ..vision import resize

    if pixels.shape[:2] == (size, size):
        return pixels
    x = torch.from_numpy(np.ascontiguousarray(pixels)).permute(2, 0, 1)[None].float() / 255
    out = resize(x, (size, size))[0].permute(1, 2, 0)
    return (out * 255).round().clamp(0, 255).to(torch.uint8).numpy()


def run_episode(env, *, seed: int, noise: float, horizon: int, image_size: int) -> tuple[dict[str, np.ndarray], bool]:
    """One expert episode: its frames in the layout and whether it succeeded."""
    rng = np.random.default_rng(seed)
    obs, _ = env.reset(seed=seed)
    if obs["pixels"].shape[:2] != (RENDER_SIZE, RENDER_SIZE):
        raise RuntimeError(f"LeRobot's MetaworldEnv rendered {obs['pixels'].shape}, not {RENDER_SIZE}x{RENDER_SIZE}")
    images, states, actions, rewards, successes = [], [], [], [], []
    success = False
    for _ in range(horizon):
        action = np.asarray(env.expert_policy.get_action(env._env.last), dtype=np.float64)
        if noise > 0:
            action = action + noise * rng.standard_normal(action.shape)
        action = np.clip(action, -1.0, 1.0).astype(np.float32)
        images.append(to_stored_frame(obs["pixels"], image_size))
        states.append(np.asarray(obs["agent_pos"], dtype=np.float32))
        actions.append(action)
        obs, reward, terminated, _, info = env.step(action)
        rewards.append(reward)
        successes.append(bool(info["is_success"]))
        if terminated:  # LeRobot's env terminates on success (and then resets itself)
            success = successes[-1]
            break
    frames = {OBS_IMAGE: np.stack(images), OBS_STATE: np.stack(states), ACTION: np.stack(actions),
              **reward_done_success(np.asarray(rewards), success, np.asarray(successes))}
    return frames, success


def run(args: argparse.Namespace) -> DatasetSummary:
    for name, value, low in (("--episodes", args.episodes, 1), ("--image-size", args.image_size, 8),
                             ("--horizon", args.horizon, 1)):
        if value is not None and value < low:
            raise DataError(f"{name} must be >= {low}, got {value}")
    for name, value, high, why in (("--horizon", args.horizon, MAX_PATH_LENGTH, "MetaWorld's episode limit"),
                                   ("--image-size", args.image_size, RENDER_SIZE, "the rendered frames' size")):
        if value > high:
            raise DataError(f"{name} must be <= {high} ({why}), got {value}")
    if args.noise < 0:
        raise DataError(f"--noise must be >= 0, got {args.noise}")
    max_attempts = attempt_budget(args)
    check_target(args.root, args.overwrite)
    env = make_env(args.task)
    task = env.task
    stats = CollectionStats(task=task)
    meta = {"source": SOURCE, "env": "metaworld", "task": task, "camera": METAWORLD_CAMERA,
            "render_size": [RENDER_SIZE, RENDER_SIZE], "image_size": [args.image_size, args.image_size],
            "resize": "lerobot_gralp.vision.resize (bilinear, antialiased)", "noise": args.noise,
            "horizon": args.horizon, "keep_failures": bool(args.keep_failures), "stats": {}}

    def episodes() -> Iterator[Episode]:
        while len(stats.seeds) < args.episodes and stats.attempts < max_attempts:
            seed = args.seed + stats.attempts
            start = time.perf_counter()
            frames, success = run_episode(env, seed=seed, noise=args.noise, horizon=args.horizon,
                                          image_size=args.image_size)
            stats.seconds += time.perf_counter() - start
            stats.attempts += 1
            stats.steps += len(frames[ACTION])
            stats.successes += int(success)
            if not (success or args.keep_failures):
                continue
            stats.seeds.append(seed)
            stats.success.append(success)
            yield Episode(frames=frames, task=env.task_description, source_id=f"seed {seed}")
        check_shortfall(stats, args)
        meta["stats"] = {**stats.__dict__, "success_rate": stats.success_rate}

    try:
        summary = write_lerobot_dataset(episodes(), repo_id=args.repo_id, root=args.root, fps=FPS,
                                        layout=metaworld_layout((args.image_size, args.image_size)),
                                        overwrite=args.overwrite, robot_type="sawyer", gralp_meta=meta,
                                        total=args.episodes, desc=f"collect metaworld {task}")
    finally:
        env.close()
    summary.extra.update(stats=stats)
    print(stats.line().replace("scripted", "metaworld expert", 1))
    return summary
