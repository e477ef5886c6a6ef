"""Diagnostics of a trained GRALP model on dataset chunks (no env needed); ``gralp-diagnose`` prints them.

* :func:`health_report`: the checkpoint's health on held-out dataset chunks: is the critic's value on the
  data a calibrated return (min(Q1, Q2) against the discounted Monte-Carlo return of the same chunk
  starts), does it rank the latents CEM searches below the data, and does the decoder use z.
* :func:`reconstruction_errors`: how well the deterministic DDIM decode reproduces dataset chunks from the
  posterior latent, the prior mean, and a shuffled (wrong) latent. A decoder that ignores z scores the
  same for all three (posterior collapse); a useful one is much worse with the shuffled latent. It also
  reports the error's systematic part (the offset every chunk shares) and decodes the posterior latent from
  zeros instead of the fixed ``decode_noise`` starts (deterministic starts are discussed in
  ``docs/method.md``).
* :func:`latent_sensitivity`: mean ||Delta a|| of the decoded chunk against ||Delta z|| for random latent
  directions, the quantity of the paper's Fig. 3 (Z-force keeps it from collapsing to ~0).
* :func:`discounted_returns`: the Monte-Carlo returns the critic's values are compared with.
* :func:`held_out_episodes`: which episodes of a dataset a checkpoint did not train on.

All action errors are in normalised action units (MIN_MAX: [-1, 1]), per action dimension and step.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch
from torch import Tensor

from .cem import mixture_cem_refine
from .modeling_gralp import GralpPolicy
from .planner import heaviest_component, plan_components
from .protocol import split_episodes


def _current_segment(policy: GralpPolicy, batch: dict[str, Tensor]):
    w = policy._window(batch)
    last = policy.config.planner_context - 1
    return w, w.boundary[:, last], w.seg_states[:, last], w.seg_actions[:, last], w.action_is_pad[:, last]


# ---------------------------------------------------------------------------------------------
# Monte-Carlo returns and held-out episodes
# ---------------------------------------------------------------------------------------------
def discounted_returns(rewards: Tensor, episode_index: Tensor, terminal: Tensor, discount: float) -> Tensor:
    """Per-frame discounted return to the end of the episode, G_t = sum_k gamma^k r_{t+k}, by the target's rules.

    rewards, episode_index: (N,) in dataset order (each episode's frames contiguous); terminal: per-episode
    flags indexed by episode index (True: the episode ended in a terminal state). After a terminal, the
    return is every reward to the end. After a time-out, the last reward is left out, as the H-step target
    leaves it out (``critics.h_step_target`` cuts a time-out segment one step short), and the unobserved
    rest of the episode counts as 0, so G_t is a lower bound of the return the behaviour would have had.
    """
    rewards = rewards.double().view(-1)
    episode_index = episode_index.long().view(-1)
    out = torch.zeros_like(rewards)
    starts = torch.nonzero(torch.diff(episode_index, prepend=episode_index[:1] - 1)).view(-1).tolist()
    for begin, end in zip(starts, [*starts[1:], len(rewards)], strict=True):
        r = rewards[begin:end].clone()
        if not bool(terminal[episode_index[begin]]):
            r[-1] = 0.0
        g = 0.0
        for t in range(len(r) - 1, -1, -1):
            g = float(r[t]) + discount * g
            out[begin + t] = g
    return out.float()


def training_record(checkpoint: str | Path) -> dict | None:
    """The ``dataset`` section of the ``train_config.json`` beside a checkpoint (``lerobot-train`` writes it into
    ``pretrained_model/``; ``scripts/sweep.py --save`` too), or None when there is none."""
    path = Path(checkpoint) / "train_config.json"
    if not path.is_file():
        return None
    return json.loads(path.read_text()).get("dataset")


def held_out_episodes(record: dict | None, repo_id: str, root: str | Path | None, episode_tasks: list
                      ) -> tuple[list[int], bool | None, str]:
    """(episodes to diagnose, whether they are held out, a sentence saying how they were chosen).

    ``record`` is :func:`training_record`'s answer. On the dataset the checkpoint trained on, the episodes it
    did not train on (``--dataset.episodes`` and ``--dataset.eval_split``, split by LeRobot's rule:
    :func:`lerobot_gralp.protocol.split_episodes`); on another dataset, all of them. Without a record, or when
    training used every episode, all episodes, and the sentence says that they include training data.
    """
    everything = list(range(len(episode_tasks)))
    if record is None:
        return everything, None, ("the checkpoint records no training data (no train_config.json beside it): "
                                  "these chunks may include episodes it trained on")
    same_repo = record.get("repo_id") == repo_id
    same_root = root is None or record.get("root") is None or Path(record["root"]).resolve() == Path(root).resolve()
    if not (same_repo and same_root):
        return everything, True, (f"the checkpoint trained on {record.get('repo_id')} ({record.get('root')}), "
                                  f"not on this dataset: every episode is held out")
    train, _ = split_episodes(episode_tasks, float(record.get("eval_split") or 0.0), record.get("episodes"))
    trained = set(train)
    held = [ep for ep in everything if ep not in trained]
    if not held:
        return everything, False, ("the checkpoint trained on every episode of this dataset: these are training "
                                   "episodes (train with --dataset.eval_split=0.1 to hold some out)")
    return held, True, f"{len(held)} episodes the checkpoint did not train on (of {len(everything)})"


# ---------------------------------------------------------------------------------------------
# The health report
# ---------------------------------------------------------------------------------------------
def _spearman(x: Tensor, y: Tensor) -> float:
    from scipy.stats import spearmanr

    if len(x) < 3 or x.std() == 0 or y.std() == 0:
        return float("nan")
    return float(spearmanr(x.numpy(), y.numpy()).statistic)


@torch.no_grad()
def chunk_values(policy: GralpPolicy, batch: dict[str, Tensor], generator: torch.Generator,
                 offsupport_sigma: float = 2.0) -> dict[str, Tensor]:
    """Per-chunk values on a preprocessed batch of windows (the current segment of each), all (B,):

    ``q_data``: min(Q1, Q2)(s, z_D) on the posterior latent of the chunk; ``informative``: the TD term trains
    this segment (False e.g. for a time-out's last frame); ``q_offsupport``: min Q at a sample of the planner's
    Gaussian (a mixture planner's heaviest component) widened to ``offsupport_sigma`` times its std (where CEM
    searches, farther out than the planner's own samples); ``q_planner_mean``: min Q at that Gaussian's mean;
    ``q_cem``: min Q of the latent CEM picks (as at acting time); ``v``: V(s); ``mse_posterior`` /
    ``mse_shuffled``: decode error of the chunk from its posterior latent and from another chunk's, per valid
    step; ``valid_steps``.
    """
    c = policy.config
    w = policy._window(batch)
    z = policy.encode_window(w)
    y, informative = policy.h_step_targets(w, batch)
    s, z_data = w.boundary[:, -2], z[:, -1]
    weights, means, stds = (x[:, -1] for x in plan_components(policy.plan_over_window(w, z, rtg=y if c.use_rtg
                                                                                      else None)))
    mean, std = heaviest_component(weights, means, stds)  # the planner's Gaussian (its heaviest component)
    q = policy.critic.q_min
    eps = torch.randn(mean.shape, generator=generator).to(mean.device)
    z_off = mean + offsupport_sigma * std * eps

    def score(candidates: Tensor) -> Tensor:
        return policy.critic.q_min_candidates(s, candidates)

    with torch.random.fork_rng():
        torch.manual_seed(int(torch.randint(0, 2**31 - 1, (), generator=generator)))
        _, q_cem = mixture_cem_refine(score, weights, means, stds, c.cem_iterations, c.cem_population,
                                      c.cem_elite_fraction, c.cem_min_std, c.planner_min_component_weight)
    actions, pad = w.seg_actions[:, -1], w.action_is_pad[:, -1]
    valid = (~pad).to(actions.dtype)
    perm = torch.randperm(len(s), generator=generator).to(s.device)
    errors = {}
    for name, latent in (("posterior", z_data), ("shuffled", z_data[perm])):
        err = (policy.cdae.decode(s, latent) - actions).pow(2).mean(dim=-1)  # (B, H)
        errors[f"mse_{name}"] = (err * valid).sum(dim=1)
    return {
        "q_data": q(s, z_data), "informative": informative[:, -1] > 0, "q_offsupport": q(s, z_off),
        "q_planner_mean": q(s, mean), "q_cem": q_cem, "v": policy.critic.v(s), "valid_steps": valid.sum(dim=1),
        **errors,
    }


@torch.no_grad()
def health_report(policy: GralpPolicy, preprocess, windows, frames: Tensor, returns: Tensor,
                  terminal_frames: Tensor, seed: int = 0, batch_size: int = 256) -> dict:
    """The ``gralp-diagnose`` report on the chunks that start at ``frames`` (absolute dataset indices).

    ``windows``: a :class:`~lerobot_gralp.windows.InMemoryWindows` over the dataset with the policy's delta
    indices; ``returns``: :func:`discounted_returns` of every frame, in the policy's reward units
    (``reward_scale`` applied); ``terminal_frames``: per frame, whether its episode ended in a terminal state.
    Chunks the TD term never trains (a time-out's last frame) are left out of the value statistics.

    Keys: ``q_data_mean`` / ``q_data_max`` (min(Q1, Q2) on posterior latents), ``mc_return_mean`` /
    ``mc_return_max``, ``q_bias_mean`` (mean of Q - G), ``q_bias_terminal_episodes`` /
    ``q_bias_timeout_episodes`` (the same over chunks of episodes that ended in a terminal state / by a
    time-out, where G is a lower bound), ``q_mc_spearman`` (rank correlation of Q and G),
    ``q_offsupport_minus_data`` (mean Q of planner-Gaussian samples at 2 sigma minus mean Q on the data),
    ``q_planner_mean_minus_data``, ``q_cem_minus_data`` (how far CEM climbs above the data's values),
    ``v_mean``, ``decode_mse_posterior`` / ``decode_mse_shuffled`` (decode error from the chunk's own /
    another chunk's latent), ``action_variance`` (of the normalised dataset actions, the error of a decoder
    that always outputs the mean), ``n_chunks``.
    """
    g = torch.Generator().manual_seed(seed)
    parts: dict[str, list[Tensor]] = {}
    for begin in range(0, len(frames), batch_size):
        idx = frames[begin:begin + batch_size]
        batch = preprocess(windows.get(idx))
        values = chunk_values(policy, batch, g)
        values["action"] = batch["action"]
        values["action_is_pad"] = batch["action_is_pad"]
        for key, value in values.items():
            parts.setdefault(key, []).append(value.cpu())
    v = {key: torch.cat(value) for key, value in parts.items()}
    fit = v["informative"]
    q, mc, term = v["q_data"][fit], returns[frames][fit], terminal_frames[frames][fit]
    bias = q - mc
    steps = v["valid_steps"].sum()
    actions = v["action"][~v["action_is_pad"]]

    def mean_or_nan(x: Tensor) -> float:
        return float(x.mean()) if len(x) else float("nan")

    return {
        "q_data_mean": mean_or_nan(q),
        "q_data_max": float(q.max()) if len(q) else float("nan"),
        "mc_return_mean": mean_or_nan(mc),
        "mc_return_max": float(mc.max()) if len(mc) else float("nan"),
        "q_bias_mean": mean_or_nan(bias),
        "q_bias_terminal_episodes": mean_or_nan(bias[term]),
        "q_bias_timeout_episodes": mean_or_nan(bias[~term]),
        "q_mc_spearman": _spearman(q, mc),
        "q_offsupport_minus_data": mean_or_nan(v["q_offsupport"][fit]) - mean_or_nan(q),
        "q_planner_mean_minus_data": mean_or_nan(v["q_planner_mean"][fit]) - mean_or_nan(q),
        "q_cem_minus_data": mean_or_nan(v["q_cem"][fit]) - mean_or_nan(q),
        "v_mean": mean_or_nan(v["v"][fit]),
        "decode_mse_posterior": float(v["mse_posterior"].sum() / steps),
        "decode_mse_shuffled": float(v["mse_shuffled"].sum() / steps),
        "action_variance": float(actions.var(dim=0).mean()),
        "n_chunks": int(fit.sum()),
    }


def dataset_returns(policy: GralpPolicy, windows) -> tuple[Tensor, Tensor]:
    """(per-frame Monte-Carlo returns in the policy's reward units, per-frame terminal flags) of the dataset
    behind ``windows``, with the policy's discount and its reading of episode ends (``episode_end``)."""
    c = policy.config
    episode_of = windows.episode_of
    if c.episode_end == "auto" or c.reward_from != "dataset":
        if policy._episode_terminal is None:
            raise ValueError("episode_end='auto' and reward_from='success'|'episode_end' need the policy built "
                             "with dataset_meta")
        terminal = policy._episode_terminal.cpu()
    else:
        terminal = torch.full((int(episode_of.max()) + 1,), c.episode_end == "terminal")
    if c.reward_from == "dataset":
        rewards = windows.columns["next.reward"].float().view(-1) * c.reward_scale
    else:  # 1 on the last frame of each successful episode
        rewards = policy.derived_frame_rewards(windows.columns["index"].long().view(-1), episode_of) * c.reward_scale
    return discounted_returns(rewards, episode_of, terminal, c.discount), terminal[episode_of]


def format_report(report: dict) -> str:
    """A short human-readable table of a :func:`health_report` (the JSON line carries every key)."""
    def f(key: str) -> str:
        value = report.get(key, float("nan"))
        return "nan" if isinstance(value, float) and math.isnan(value) else f"{value:.3f}"

    lines = [
        f"critic on the data    Q mean {f('q_data_mean')}  max {f('q_data_max')}   |  MC return mean "
        f"{f('mc_return_mean')}  max {f('mc_return_max')}",
        f"calibration           Q - G mean {f('q_bias_mean')} (terminal episodes {f('q_bias_terminal_episodes')}, "
        f"time-outs {f('q_bias_timeout_episodes')})   Spearman(Q, G) {f('q_mc_spearman')}",
        f"conservatism          Q off support - Q data {f('q_offsupport_minus_data')}   planner mean - data "
        f"{f('q_planner_mean_minus_data')}   CEM - data {f('q_cem_minus_data')}",
        f"decoder               MSE posterior z {f('decode_mse_posterior')}   shuffled z {f('decode_mse_shuffled')}"
        f"   action variance {f('action_variance')}",
    ]
    return "\n".join(lines)


# ---------------------------------------------------------------------------------------------
# Older batch-level diagnostics (scripts/sweep.py)
# ---------------------------------------------------------------------------------------------
@torch.no_grad()
def reconstruction_errors(policy: GralpPolicy, batch: dict[str, Tensor], seed: int = 0) -> dict[str, float]:
    """Action errors of decoded chunks on a preprocessed batch.

    ``mse_posterior`` / ``mse_prior`` / ``mse_shuffled``: MSE for the posterior mean, the prior mean and a
    shuffled latent, decoded as at acting time. ``offset_posterior``: RMS over the chunk's (step, action)
    entries of the batch-mean error for the posterior latent, the part of the error that repeats in every
    chunk (``decode_starts`` shrinks it). ``mse_zero_start``: the posterior latent decoded from x_K = 0.
    """
    _, s, states, actions, pad = _current_segment(policy, batch)
    posterior = policy.cdae.posterior(states, actions, pad).mean
    prior = policy.cdae.prior(s).mean
    perm = torch.randperm(len(s), generator=torch.Generator().manual_seed(seed)).to(s.device)
    valid = ~pad
    out = {"action_variance": actions[valid].var(dim=0).mean().item()}
    for name, z in (("posterior", posterior), ("prior", prior), ("shuffled", posterior[perm])):
        err = policy.cdae.decode(s, z) - actions
        out[f"mse_{name}"] = err.pow(2).mean(dim=-1)[valid].mean().item()
        if name == "posterior":
            w = valid.unsqueeze(-1).to(err.dtype)
            offset = (err * w).sum(dim=0) / w.sum(dim=0).clamp(min=1.0)  # (H, A)
            out["offset_posterior"] = offset.pow(2).mean().sqrt().item()
    zeros = torch.zeros_like(policy.cdae.decode_noise[:1])
    err = (policy.cdae.decode(s, posterior, starts=zeros) - actions).pow(2).mean(dim=-1)
    out["mse_zero_start"] = err[valid].mean().item()
    return out


@torch.no_grad()
def latent_sensitivity(policy: GralpPolicy, batch: dict[str, Tensor], radii=(0.25, 0.5, 1.0, 2.0),
                       seed: int = 0) -> dict[float, float]:
    """{||Delta z||: mean ||Delta a||_2 over the chunk} around each sample's posterior latent."""
    _, s, states, actions, pad = _current_segment(policy, batch)
    z = policy.cdae.posterior(states, actions, pad).mean
    base = policy.cdae.decode(s, z)
    g = torch.Generator().manual_seed(seed)
    direction = torch.randn(z.shape, generator=g).to(z.device)
    direction = direction / direction.norm(dim=-1, keepdim=True)
    return {r: (policy.cdae.decode(s, z + r * direction) - base).flatten(1).norm(dim=-1).mean().item()
            for r in radii}
