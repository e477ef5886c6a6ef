"""GralpPolicy: GRALP as a LeRobot policy. It wires the modules and owns no math of its own.

Training runs both stages inside one ``lerobot-train`` run. LeRobot calls ``forward`` -> backward ->
optimizer step -> ``update()`` once per step; the policy picks the stage from ``train_step``, a buffer that
is saved in every checkpoint (so ``--resume`` continues in the right stage):

* steps ``[0, stage1_steps)``: stage 1, the CDAE (:mod:`lerobot_gralp.cdae`), Eq. 5-7;
* steps ``>= stage1_steps``: stage 2 with the CDAE frozen: latent critics (:mod:`lerobot_gralp.critics`),
  the proposal head and the planner (:mod:`lerobot_gralp.planner`), Eq. 8-12; ``update()`` moves the
  target critic by Polyak averaging.

The dataset window (``GralpConfig.observation_delta_indices``) is a stack of L = ``planner_context``
consecutive H-step segments ending with the current one, plus the successor state s_{t+H}:

    frames  t-(L-1)H ............ t-H ........ t ........ t+H-1, t+H
    tokens  [ segment 0 ] ... [ segment L-2 ] [ segment L-1 = now ]  s_{t+H}

The same window serves every observation key (LeRobot applies one delta list to all of them). Each valid
segment is a CDAE training example in stage 1 and a critic transition in stage 2; the L chunk-boundary
states with the skills between them are the planner's tokens. Latents are encoded on the fly by the frozen
posterior (its mean), because lerobot-train has no hook to precompute an encoded dataset. Segments that
start before the episode (padding, ``*_is_pad``) are masked everywhere. The current segment may run past
the episode's end: its padded actions are masked in the decoder loss, its padded rewards count as 0, and
its target bootstraps from the last recorded state after a time-out but not after a terminal (see
``GralpConfig.episode_end``; ``next.done`` has no window in LeRobot, so the terminal flag of each episode
is read from the dataset's per-episode statistics).

Acting: ``select_action`` plans at each chunk boundary (planner Gaussian -> CEM scored by min(Q1, Q2) ->
deterministic DDIM decode of the best z), queues the H actions (the first ``n_action_steps`` of them when set)
and pops one per call, like LeRobot's ACT and diffusion policies.
"""

from __future__ import annotations

import contextlib
import copy
import logging
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass, replace
from pathlib import Path

import torch
from lerobot.policies.pretrained import PreTrainedPolicy
from lerobot.utils.constants import ACTION, DONE, OBS_STATE, REWARD, SUCCESS, TRUNCATED
from torch import Tensor, nn

from .cdae import CDAE, diffusion_loss, fixed_starts, kl_loss, zforce_loss
from .configuration_gralp import ACTING_FIELDS, GralpConfig
from .critics import (
    LatentCritic,
    conservative_gap,
    cql_proposals,
    cql_q_loss,
    expectile_value_loss,
    h_step_target,
    polyak_update,
    support_closeness,
)
from .nn_utils import detached
from .planner import (
    CausalPlanner,
    Plan,
    ProposalHead,
    awr_planner_loss,
    awr_weights,
    heaviest_component,
    proposal_matching_loss,
)
from .traced import CriticCEM, Decode, PlannerLast, PosteriorMean, TracedCalls
from .vision import CameraEncoder

logger = logging.getLogger(__name__)


@dataclass
class Window:
    """A training batch cut into L segments of H steps (see the module docstring)."""

    seg_states: Tensor  # (B, L, H, S)
    seg_actions: Tensor  # (B, L, H, A)
    action_is_pad: Tensor  # (B, L, H)
    boundary: Tensor  # (B, L+1, S): s at t-(L-1)H, ..., t, t+H
    boundary_is_pad: Tensor  # (B, L+1)

    @property
    def valid(self) -> Tensor:
        """(B, L): segment j starts inside the episode."""
        return ~self.boundary_is_pad[:, :-1]


def _process_rank() -> int:
    """This process's rank in a torch.distributed run (accelerate's DDP), 0 outside one."""
    dist = torch.distributed
    return dist.get_rank() if dist.is_available() and dist.is_initialized() else 0


def _episode_table(dataset_meta, columns: list[str]) -> tuple[Tensor, dict[str, Tensor]]:
    """(episode indices, {column: (n_episodes, k) tensor}) from a dataset's per-episode metadata (meta/episodes)."""
    from lerobot.datasets.io_utils import load_nested_dataset
    from lerobot.datasets.utils import EPISODES_DIR

    episodes = load_nested_dataset(Path(dataset_meta.root) / EPISODES_DIR).select_columns(["episode_index", *columns])
    index = torch.as_tensor(episodes["episode_index"]).long()
    return index, {col: torch.as_tensor(episodes[col]).reshape(len(index), -1) for col in columns}


class GralpPolicy(PreTrainedPolicy):
    config_class = GralpConfig
    name = "gralp"

    def __init__(self, config: GralpConfig, dataset_stats=None, dataset_meta=None, **kwargs):
        super().__init__(config)
        config.validate_features()
        self.config = config
        # Cameras (observation.images.*): one feature vector each, after the state keys in s (lerobot_gralp.vision).
        # Built only when there are cameras: a state-only policy draws the same weights and has the same state dict.
        self.cameras = CameraEncoder(config) if config.image_keys else None
        self.state_dim = (sum(config.input_features[k].shape[0] for k in config.state_keys)
                          + (self.cameras.feature_dim if self.cameras is not None else 0))
        self.action_dim = config.output_features[ACTION].shape[0]
        dz = config.latent_dim

        self.cdae = CDAE(config, self.state_dim, self.action_dim)
        self.critic = LatentCritic(self.state_dim, dz, config.critic_hidden_dim, config.critic_layers)
        self.critic_target = copy.deepcopy(self.critic).requires_grad_(False)
        self.planner = CausalPlanner(self.state_dim, dz, config.planner_dim, config.planner_layers,
                                     config.planner_heads, config.planner_context, config.planner_dropout,
                                     config.use_rtg, config.latent_min_std, config.planner_components)
        self.proposal = ProposalHead(self.state_dim, dz, config.critic_hidden_dim, config.latent_min_std)
        # Number of training forward passes so far; selects the stage and is checkpointed.
        self.register_buffer("train_step", torch.zeros((), dtype=torch.long))
        # Seed of the per-step random streams (drawn from the global RNG, which lerobot-train seeds).
        self.register_buffer("rng_seed", torch.randint(0, 2**31 - 1, (), dtype=torch.long))
        if (dataset_meta is not None and config.stage2_steps > 0 and config.reward_from == "dataset"
                and REWARD not in dataset_meta.features):
            raise ValueError(
                f"dataset {dataset_meta.repo_id} has no '{REWARD}' feature, which GRALP's stage 2 (critics and "
                "planner) reads by default. Derive the reward instead: --policy.reward_from=success (reward 1 on the "
                "last frame of the episodes with a 'next.success' frame) or --policy.reward_from=episode_end (every "
                "episode a successful demonstration); or convert the data with rewards, or set "
                "--policy.stage2_steps=0 to train the CDAE only"
            )
        #: per episode (first frame, last frame, success) when the reward is derived (``reward_from``), else None
        self._episode_bounds = self._derived_reward_table(dataset_meta)
        if self._episode_bounds is not None:
            self._episode_terminal = self._episode_bounds[2]  # derived rewards end in a terminal where they are 1
        else:
            self._episode_terminal = (self._episode_terminal_flags(dataset_meta) if config.episode_end == "auto"
                                      else None)
        self._warned_past_schedule = False
        self._warned_untrained_stage2 = False
        self._traced = TracedCalls()
        self._build_acting_modules()
        self.reset()

    # ------------------------------------------------------------------------------------------
    # LeRobot API
    # ------------------------------------------------------------------------------------------
    @classmethod
    def from_pretrained(cls, pretrained_name_or_path, *, config: GralpConfig | None = None, **kwargs):
        """LeRobot's ``from_pretrained``; the camera backbone is built without reading
        ``pretrained_backbone_weights`` again, since the checkpoint's own weights replace them (a checkpoint then
        loads on a machine without that file)."""
        if config is None:
            hub = {k: kwargs.pop(k) for k in ("force_download", "resume_download", "proxies", "token", "cache_dir",
                                              "local_files_only", "revision") if k in kwargs}
            config = GralpConfig.from_pretrained(pretrained_name_or_path, **hub)
            kwargs.update(hub)
        if getattr(config, "pretrained_backbone_weights", None) is not None:
            config = replace(config, pretrained_backbone_weights=None)
        return super().from_pretrained(pretrained_name_or_path, config=config, **kwargs)

    def get_optim_params(self) -> list[dict]:
        c = self.config
        return [
            {"params": list(self.cdae.parameters()) + self._camera_parameters(), "lr": c.cdae_lr},
            {"params": list(self.critic.parameters()), "lr": c.critic_lr},
            {"params": list(self.planner.parameters()) + list(self.proposal.parameters()), "lr": c.planner_lr},
        ]

    def _camera_parameters(self) -> list[nn.Parameter]:
        """The camera encoder's parameters: trained with the CDAE in stage 1, frozen with it in stage 2."""
        return list(self.cameras.parameters()) if self.cameras is not None else []

    def reset(self) -> None:
        """Clear the action queue and the planner context (call at every env reset)."""
        self._queue: deque[Tensor] = deque(maxlen=self.config.action_steps)
        # One record per chunk boundary (B, M, ...): the planner's tokens are every (H / n_action_steps)-th.
        self._ctx: dict[str, Tensor] | None = None
        self._last_z: Tensor | None = None
        # (state, action) of the last H select_action calls, in normalised units, and the calls since the last plan.
        self._executed: deque[tuple[Tensor, Tensor]] = deque(maxlen=self.config.horizon)
        self._steps_since_plan = 0

    def set_acting(self, **overrides) -> None:
        """Change how this trained policy acts, leaving its weights as they are: the ``ACTING_FIELDS`` of
        GralpConfig (``use_cem``, ``cem_*``, ``planner_min_component_weight``, ``decode_starts``,
        ``decode_aggregate``, ``n_action_steps``, ``traced_acting``), validated as the config validates them.
        ``decode_starts`` rebuilds the fixed DDIM starts. Clears the action queue and planner context."""
        if unknown := sorted(set(overrides) - ACTING_FIELDS):
            raise ValueError(f"set_acting: {unknown} are not acting-time fields (allowed: {sorted(ACTING_FIELDS)})")
        checked = replace(self.config, **overrides)  # GralpConfig.__post_init__ checks and resolves the new values
        for key in overrides:
            setattr(self.config, key, getattr(checked, key))
        starts = self.cdae.decode_noise
        if starts.shape[0] != self.config.decode_starts:
            self.cdae.decode_noise = fixed_starts(self.config.decode_starts, *starts.shape[1:]).to(starts.device)
        self._build_acting_modules()
        self.reset()

    def _build_acting_modules(self) -> None:
        """The modules a chunk boundary runs (:mod:`lerobot_gralp.traced`); drops their traces."""
        c = self.config
        self._traced.clear()
        self._acting = {
            "planner": PlannerLast(self.planner),
            "cem": CriticCEM(self.critic, c),
            "decode": Decode(self.cdae),
            "posterior": PosteriorMean(self.cdae.posterior),
        }

    def _act(self, name: str, *inputs: Tensor):
        """Run one acting module: traced (``config.traced_acting``) unless the policy is training."""
        module, c = self._acting[name], self.config
        if c.traced_acting and not self.training:  # a trace holds the eval mode (no dropout) fixed
            settings = (c.cem_iterations, c.cem_population, c.cem_elite_fraction, c.cem_min_std,
                        c.planner_min_component_weight, c.num_inference_steps, c.decode_aggregate)
            return self._traced(name, module, *inputs, settings=settings)
        return module(*inputs)

    @property
    def stage(self) -> int:
        """The stage the next training step runs: 1 (CDAE) or 2 (critics + planner)."""
        return 1 if int(self.train_step) < self.config.stage1_steps else 2

    def forward(self, batch: dict[str, Tensor], reduction: str = "mean") -> tuple[Tensor, dict]:
        if reduction != "mean":
            raise ValueError(
                "GRALP's losses mix per-segment, per-position and per-proposal terms and have no per-sample "
                f"form; reduction={reduction!r} (lerobot-train's sample weighting) is not supported"
            )
        stage = self.stage
        window = self._window(batch)
        with self._step_rng():
            if stage == 1:
                loss, info = self._stage1_loss(window)
            else:
                loss, info = self._stage2_loss(window, batch)
        if self.training:
            self.train_step += 1
            self._warn_past_schedule()
        info["stage"] = stage
        return loss, info

    @contextlib.contextmanager
    def _step_rng(self) -> Iterator[None]:
        """Draw this step's noise from a stream seeded by (rng_seed, train_step), leaving the global RNG as is.

        Training randomness (latent samples, diffusion noise and steps, state dropout, CQL proposals,
        Transformer dropout) is then a function of the checkpointed step counter and the batch alone, and
        lerobot-train's data order is sample-exact on resume: ``--resume`` reproduces the losses of an
        uninterrupted run with the same seed. In a multi-process run (``accelerate launch``) each rank draws its
        own stream (rank 0's is the single-process one), so a global batch of N ranks x B samples gets N x B
        independent draws rather than N copies of B.
        """
        device = self.train_step.device
        devices = [device] if device.type == "cuda" else []
        with torch.random.fork_rng(devices=devices, device_type=device.type if devices else "cuda"):
            torch.manual_seed(int(self.rng_seed) * 1_000_003 + int(self.train_step)
                              + _process_rank() * 1_000_000_007)  # CPU generators keep 32 bits of a seed
            yield

    def update(self) -> None:
        """Called by lerobot-train after each optimizer step: Polyak-average the target critic in stage 2."""
        if int(self.train_step) > self.config.stage1_steps:
            polyak_update(self.critic_target, self.critic, self.config.target_update_tau)

    @torch.no_grad()
    def select_action(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """One action per call (B, A); a new H-step chunk is planned when the queue is empty, and its first
        ``GralpConfig.action_steps`` actions (half of H by default) are queued."""
        state = self.acting_state(batch)
        if self._executed and self._executed[-1][0].shape[0] != state.shape[0]:
            logger.warning("batch size changed from %d to %d without reset(): resetting the policy",
                           self._executed[-1][0].shape[0], state.shape[0])
            self.reset()
        if not self._queue:
            chunk = self.predict_action_chunk(batch, state=state)
            self._queue.extend(chunk[:, : self.config.action_steps].transpose(0, 1))
        action = self._queue.popleft()
        self._executed.append((state, action))
        self._steps_since_plan += 1
        return action

    @torch.no_grad()
    def predict_action_chunk(self, batch: dict[str, Tensor], **kwargs) -> Tensor:
        """Plan at a chunk boundary and decode the chosen skill: (B, H, A) normalised actions.

        Each call is one chunk boundary: the current state and the skill executed over the H steps before it
        are appended to the planner context. That skill is encoded, as in training, by the posterior from the
        states seen and actions emitted by ``select_action`` over those H steps (none before H steps of the
        episode have passed, as in training, where a segment starting before the episode is padding); when the
        call was not reached through ``n_action_steps`` ``select_action`` calls since the previous one, the
        latent chosen there stands in. With ``n_action_steps`` < H the context assumes that spacing: drive such
        a policy through ``select_action``.
        """
        self._warn_untrained_stage2()
        state = kwargs.get("state")  # select_action passes the planning state it has already built from ``batch``
        if state is None:
            state = self.acting_state(batch)
        z = self.refine_skill(state, *self.plan_skill(state))
        self._last_z = z
        return self._act("decode", state, z)

    def plan_skill(self, state: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        """Push this chunk boundary onto the planner context; the planner's components: weights (B, K), means
        and stds (B, K, Dz) (K = ``planner_components``, 1 for the paper's Gaussian)."""
        c = self.config
        ctx = self._push_context(state, self._executed_skill())
        self._steps_since_plan = 0
        rtg = [ctx["rtg"]] if c.use_rtg else []
        return self._act("planner", ctx["states"], ctx["prev"], ctx["has_prev"], ctx["pad"], *rtg)

    def refine_skill(self, state: Tensor, weights: Tensor, means: Tensor, stds: Tensor) -> Tensor:
        """CEM from the planner's components, scored by min(Q1, Q2): the skill to decode (B, Dz)."""
        if not self.config.use_cem:  # "Critic Ignore" ablation: decode the planner mean (its heaviest component's).
            return heaviest_component(weights, means)[0]
        return self._act("cem", state, weights, means, stds)

    # ------------------------------------------------------------------------------------------
    # Stage 1: CDAE (Eq. 5-7)
    # ------------------------------------------------------------------------------------------
    def _stage1_loss(self, w: Window) -> tuple[Tensor, dict]:
        c = self.config
        valid = w.valid
        s0 = w.boundary[:, :-1][valid]  # (N, S) segment start states
        states, actions, action_is_pad = w.seg_states[valid], w.seg_actions[valid], w.action_is_pad[valid]

        posterior = self.cdae.posterior(states, actions, action_is_pad)
        prior = self.cdae.prior(s0)
        z = posterior.rsample()
        keep = self.cdae.keep_state_mask(len(z), z.device, c.state_dropout if c.use_state_dropout else 0.0)
        noise = torch.randn_like(actions)
        k = torch.randint(0, c.num_train_timesteps, (len(z),), device=z.device)
        noisy = self.cdae.add_noise(actions, noise, k)

        l_diff = diffusion_loss(self.cdae.denoiser(noisy, k, s0, z, keep), noise, action_is_pad)
        l_kl = kl_loss(posterior, prior)
        loss = l_diff + c.beta_kl * l_kl
        info = {"diffusion_loss": l_diff.item(), "kl": l_kl.item(), "posterior_std": posterior.stddev.mean().item()}
        # Z-force needs a Jacobian, i.e. autograd: it is a training term and is skipped under no_grad
        # (e.g. lerobot-train's held-out eval loss).
        if c.use_zforce and c.zforce_weight > 0 and torch.is_grad_enabled():
            l_force, jac_norm = zforce_loss(self.cdae, actions, s0, z, keep, c.zforce_eps, c.zforce_max_norm,
                                            action_is_pad)
            loss = loss + c.zforce_weight * l_force
            info.update(zforce_loss=l_force.item(), zforce_jacobian_norm=jac_norm.item())
        info["stage1_loss"] = loss.item()
        return loss, info

    # ------------------------------------------------------------------------------------------
    # Stage 2: critics (Eq. 8-11), proposal head, planner (Eq. 11-12)
    # ------------------------------------------------------------------------------------------
    def _stage2_loss(self, w: Window, batch: dict[str, Tensor]) -> tuple[Tensor, dict]:
        c = self.config
        valid = w.valid.float()
        s = w.boundary[:, :-1]  # (B, L, S) segment start states

        with torch.no_grad():  # the CDAE is frozen; D_z is encoded on the fly
            z = self.encode_window(w)
            behaviour = self.cdae.prior(s)
            y, informative = self.h_step_targets(w, batch)
            td_weight = valid * informative
            q_target = self.critic_target.q_min(s, z)

        # V: expectile regression (Eq. 11) towards min Q of the target critic, or towards the H-step target itself
        v = self.critic.v(s)
        if c.value_target == "q":
            l_v = expectile_value_loss(v, q_target, c.expectile, valid)
        else:
            l_v = expectile_value_loss(v, y, c.expectile, td_weight)

        # Q1, Q2: H-step TD (Eq. 8) + latent CQL (Eq. 10)
        q1, q2 = self.critic.q(s, z)
        proposal = self.proposal(s)
        if c.use_cql and c.cql_alpha > 0:
            mu = cql_proposals(z, behaviour, detached(proposal), c.cql_num_samples, c.cql_noise_std,
                             c.cql_proposal_sources)
            q1_mu, q2_mu = self.critic.q(s.unsqueeze(2).expand(-1, -1, mu.shape[2], -1), mu)
            v_state = self.critic_target.v(s) if c.cql_estimator == "hinge_value" else None
            on_support = None if c.cql_support_width is None else support_closeness(
                mu, z, s, valid, c.cql_support_width, c.cql_support_state_width) > 0.5
            gap_1 = conservative_gap(q1, q1_mu, c.cql_estimator, c.cql_temperature, v_state, on_support)
            gap_2 = conservative_gap(q2, q2_mu, c.cql_estimator, c.cql_temperature, v_state, on_support)
        else:  # "W/O CQL" ablation: plain TD
            gap_1 = gap_2 = on_support = None
        l_q1, td1, gap1 = cql_q_loss(q1, y, gap_1, c.cql_alpha, td_weight)
        l_q2, td2, gap2 = cql_q_loss(q2, y, gap_2, c.cql_alpha, td_weight)

        # Planner: AWR with w = exp((min Q - V) / tau) (Eq. 11-12), KL to the behaviour prior
        plan = self.plan_over_window(w, z, rtg=y if c.use_rtg else None)
        advantage = q_target - v.detach()
        weights = awr_weights(advantage, c.awr_temperature, c.awr_weight_clip)
        l_pi, kl_pi = awr_planner_loss(plan, z, weights, behaviour, c.planner_kl_weight, valid)
        l_prop = proposal_matching_loss(proposal, detached(plan), valid)

        loss = l_v + l_q1 + l_q2 + l_pi + l_prop
        mask, fit = w.valid, td_weight > 0  # fit: the segments the TD term trains
        info = {
            "value_loss": l_v.item(),
            "td_loss": 0.5 * (td1 + td2).item(),
            "cql_gap": 0.5 * (gap1 + gap2).item(),
            "q_mean": torch.minimum(q1, q2)[fit].mean().item(),  # min(Q1, Q2) where the TD term fits it
            "target_mean": y[fit].mean().item(),
            "v_mean": v[mask].mean().item(),
            "advantage_mean": advantage[mask].mean().item(),
            "awr_weight_mean": weights[mask].mean().item(),
            "planner_loss": l_pi.item(),
            "planner_kl": kl_pi.item(),
            "proposal_loss": l_prop.item(),
            "stage2_loss": loss.item(),
        }
        if on_support is not None:  # the share of the valid samples' proposals the support test left out
            info["cql_on_support"] = on_support[mask].float().mean().item()
        return loss, info

    def encode_window(self, w: Window) -> Tensor:
        """The posterior mean of every segment of the window: (B, L, Dz), the latents of D_z."""
        b, length = w.valid.shape
        posterior = self.cdae.posterior(w.seg_states.flatten(0, 1), w.seg_actions.flatten(0, 1),
                                        w.action_is_pad.flatten(0, 1))
        return posterior.mean.view(b, length, -1)

    def plan_over_window(self, w: Window, z: Tensor, rtg: Tensor | None = None) -> Plan:
        """The planner's Gaussian (or mixture) over the next skill at every position of the window (batch shape (B, L)).

        Token j holds the state at the start of segment j and the skill z_{j-1} executed before it (none for
        the first token and for tokens whose previous segment lies before the episode start); padded segments
        are masked out of the attention.
        """
        prev = torch.cat([torch.zeros_like(z[:, :1]), z[:, :-1]], dim=1)
        has_prev = torch.cat([torch.zeros_like(w.valid[:, :1]), w.valid[:, :-1]], dim=1)
        return self.planner(w.boundary[:, :-1], prev, has_prev, ~w.valid, rtg=rtg)

    def h_step_targets(self, w: Window, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """Eq. 8 for every segment of the window, with the target critic's V: (y, informative), each (B, L)."""
        c = self.config
        b, length = w.valid.shape
        if c.reward_from == "dataset":
            for key in (REWARD, f"{REWARD}_is_pad"):
                if not isinstance(batch.get(key), Tensor):
                    raise KeyError(f"GRALP stage 2 needs '{key}' windows in the batch (a dataset with rewards, "
                                   f"loaded with GralpConfig.reward_delta_indices); got keys {sorted(batch)}")
            rewards, reward_is_pad = batch[REWARD], batch[f"{REWARD}_is_pad"]
        else:
            rewards, reward_is_pad = self.derived_reward_windows(batch)
        rewards = rewards.reshape(b, length, c.horizon) * c.reward_scale
        reward_is_pad = reward_is_pad.reshape(b, length, c.horizon)
        ends_terminal, ends_timeout = self._episode_ends(w, batch)
        return h_step_target(rewards, reward_is_pad, self.critic_target.v(w.boundary[:, 1:]), ends_terminal,
                             ends_timeout, c.discount)

    def _episode_ends(self, w: Window, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """(B, L) masks of segments whose episode ends inside them, in a terminal state / by a time-out.

        Only the current (last) segment can reach past the end of its episode: s_{t+H} is then padding.
        """
        terminal, timeout = torch.zeros_like(w.valid), torch.zeros_like(w.valid)
        ended = w.boundary_is_pad[:, -1]
        mode = "auto" if self.config.reward_from != "dataset" else self.config.episode_end
        if mode == "auto":
            if self._episode_terminal is None:
                raise ValueError(
                    "GralpConfig.episode_end='auto' needs the dataset metadata to know which episodes end in a "
                    "terminal state; build the policy with dataset_meta=... (lerobot-train does) or set "
                    "--policy.episode_end=terminal|timeout"
                )
            if "episode_index" not in batch:
                raise KeyError("GRALP stage 2 with episode_end='auto' needs 'episode_index' in the batch")
            flags = self._episode_terminal.to(ended.device)[batch["episode_index"].long().view(-1)]
        else:
            flags = torch.full_like(ended, mode == "terminal")
        terminal[:, -1] = ended & flags
        timeout[:, -1] = ended & ~flags
        return terminal, timeout

    def derived_reward_windows(self, batch: dict[str, Tensor]) -> tuple[Tensor, Tensor]:
        """The ``next.reward`` windows (and their ``_is_pad`` masks) that a dataset whose reward were the derived
        one (``reward_from``) would give for this batch, exactly as LeRobot cuts them: (B, len(reward_offsets)).

        The reward is 1 on the last frame of a successful episode, else 0; a window position outside the
        episode is padding and, as LeRobot does, holds the value of the nearest frame of the episode.
        """
        if self._episode_bounds is None:
            raise ValueError(f"GralpConfig.reward_from={self.config.reward_from!r} needs the dataset metadata (its "
                             "episode bounds); build the policy with dataset_meta=... (lerobot-train does)")
        for key in ("index", "episode_index"):
            if key not in batch:
                raise KeyError(f"GRALP with reward_from={self.config.reward_from!r} needs '{key}' in the batch")
        first, last, _ = (t.to(batch["index"].device) for t in self._episode_bounds)
        ep = batch["episode_index"].long().view(-1)
        offsets = torch.as_tensor(self.config.reward_offsets, device=ep.device)
        query = batch["index"].long().view(-1, 1) + offsets
        lo, hi = first[ep][:, None], last[ep][:, None]
        is_pad = (query < lo) | (query > hi)
        clamped = torch.minimum(torch.maximum(query, lo), hi)
        return self.derived_frame_rewards(clamped, ep[:, None]), is_pad

    def derived_frame_rewards(self, frame: Tensor, episode: Tensor) -> Tensor:
        """The derived reward (``reward_from``) of global frames ``frame`` of episodes ``episode``: 1 on the last
        frame of a successful episode, else 0 (float, the shape of ``frame``)."""
        _, last, success = (t.to(frame.device) for t in self._episode_bounds)
        return ((frame == last[episode]) & success[episode]).float()

    def _derived_reward_table(self, dataset_meta) -> tuple[Tensor, Tensor, Tensor] | None:
        """(first frame, last frame, success) per episode for ``reward_from`` = success / episode_end, else None.

        ``success``: an episode is successful when any of its frames has ``next.success`` (its per-episode max).
        """
        mode = self.config.reward_from
        if mode == "dataset" or dataset_meta is None:
            return None
        columns = ["dataset_from_index", "dataset_to_index"]
        if mode == "success":
            if SUCCESS not in dataset_meta.features:
                raise ValueError(f"GralpConfig.reward_from='success' needs a '{SUCCESS}' feature; dataset "
                                 f"{dataset_meta.repo_id} has {sorted(dataset_meta.features)}. Use "
                                 "--policy.reward_from=episode_end to take every episode as a successful demonstration")
            columns.append(f"stats/{SUCCESS}/max")
        index, table = _episode_table(dataset_meta, columns)
        n = int(index.max()) + 1
        first, last = torch.zeros(n, dtype=torch.long), torch.zeros(n, dtype=torch.long)
        first[index] = table["dataset_from_index"][:, 0].long()
        last[index] = table["dataset_to_index"][:, 0].long() - 1
        success = torch.zeros(n, dtype=torch.bool)
        success[index] = table[f"stats/{SUCCESS}/max"].amax(1) > 0 if mode == "success" else True
        logger.info("GRALP: reward_from=%s: %d of %d episodes end in a success (reward 1, terminal), the others in "
                    "a time-out", mode, int(success[index].sum()), len(index))
        return first, last, success

    def _episode_terminal_flags(self, dataset_meta) -> Tensor | None:
        """Per-episode "ended in a terminal state" flags from the per-episode statistics of ``next.done``.

        ``next.done`` is read as "terminated". Datasets recorded by LeRobot itself (lerobot-eval, lerobot-record)
        set it on time-outs too but then also carry ``next.truncated``: an episode counts as terminal when it
        has a done frame and no truncated frame.
        """
        if dataset_meta is None:
            return None
        if DONE not in dataset_meta.features:
            if self.config.stage2_steps == 0:
                return None  # the CDAE alone never looks at episode ends
            raise ValueError(
                f"dataset {dataset_meta.repo_id} has no '{DONE}' feature, so GRALP cannot tell episodes that end in "
                "a terminal state (no bootstrap) from time-outs (bootstrap from the last recorded state). Taking "
                "every end as a time-out would drop each episode's last reward, which in sparse-reward data is the "
                "success reward. Say which it is: --policy.episode_end=terminal (every episode ends when the task "
                "ends, e.g. at success or failure) or --policy.episode_end=timeout (episodes are cut by a step limit)"
            )
        columns = [f"stats/{DONE}/max"] + ([f"stats/{TRUNCATED}/max"] if TRUNCATED in dataset_meta.features else [])
        index, table = _episode_table(dataset_meta, columns)
        ended = [table[col].amax(dim=1) > 0 for col in columns]
        flags = torch.zeros(int(index.max()) + 1, dtype=torch.bool)
        flags[index] = ended[0] & ~ended[1] if len(ended) > 1 else ended[0]
        n_terminal = int(flags[index].sum())
        logger.info("GRALP: %d of %d episodes end in a terminal state (no bootstrap), %d in a time-out (bootstrap "
                    "from the last state)", n_terminal, len(index), len(index) - n_terminal)
        return flags

    # ------------------------------------------------------------------------------------------
    # Batch handling
    # ------------------------------------------------------------------------------------------
    def _window(self, batch: dict[str, Tensor]) -> Window:
        c = self.config
        length, horizon = c.planner_context, c.horizon
        frames = length * horizon + 1
        state = self._concat_state(batch, expected_ndim=3, frames=frames)  # (B, W, S)
        b = state.shape[0]
        actions = batch[ACTION]
        if actions.shape[1:] != (frames - 1, self.action_dim):
            raise ValueError(
                f"'{ACTION}' batch has shape {tuple(actions.shape)}; GRALP expects (B, {frames - 1}, "
                f"{self.action_dim}) from GralpConfig.action_delta_indices"
            )
        # Training needs to know where each window leaves its episode: without the masks every segment would
        # count as valid, episode ends would never be seen, and the last frame would be a self-loop.
        for key in (f"{OBS_STATE}_is_pad", f"{ACTION}_is_pad"):
            if not isinstance(batch.get(key), Tensor):
                raise KeyError(
                    f"GRALP's training batch needs '{key}' (LeRobotDataset adds it for the delta windows of "
                    f"GralpConfig); got keys {sorted(batch)}"
                )
        obs_pad, act_pad = batch[f"{OBS_STATE}_is_pad"].bool(), batch[f"{ACTION}_is_pad"].bool()
        if obs_pad.shape != (b, frames) or act_pad.shape != (b, frames - 1):
            raise ValueError(
                f"padding masks have shapes {tuple(obs_pad.shape)} ('{OBS_STATE}_is_pad') and "
                f"{tuple(act_pad.shape)} ('{ACTION}_is_pad'); GRALP expects ({b}, {frames}) and ({b}, {frames - 1})"
            )
        return Window(
            seg_states=state[:, :-1].reshape(b, length, horizon, -1),
            seg_actions=actions.reshape(b, length, horizon, -1),
            action_is_pad=act_pad.reshape(b, length, horizon),
            boundary=state[:, ::horizon],
            boundary_is_pad=obs_pad[:, ::horizon],
        )

    def _concat_state(self, batch: dict[str, Tensor], expected_ndim: int, frames: int | None = None) -> Tensor:
        parts = []
        for key in self.config.state_keys:
            if key not in batch:
                raise KeyError(f"GRALP needs '{key}' in the batch; got keys {sorted(batch)}")
            x = batch[key]
            want = self.config.input_features[key].shape[0]
            shape_ok = x.ndim == expected_ndim and x.shape[-1] == want
            if shape_ok and frames is not None:
                shape_ok = x.shape[1] == frames
            if not shape_ok:
                expected = f"(B, {frames}, {want})" if frames is not None else f"(B, {want})"
                raise ValueError(f"'{key}' has shape {tuple(x.shape)}; GRALP expects {expected}")
            parts.append(x)
        state = torch.cat(parts, dim=-1).float()
        if self.cameras is None:
            return state
        # The camera encoder learns with the CDAE (stage 1) and is frozen with it afterwards: in stage 2 and when
        # acting it runs in eval mode (centre crops, BatchNorm statistics fixed) without gradients, so s is a fixed
        # function of the observation.
        learning = torch.is_grad_enabled() and self.training and self.stage == 1
        mode = self.cameras.training
        self.cameras.train(learning)
        with torch.set_grad_enabled(learning):
            images = self.cameras(batch, lead=tuple(state.shape[:-1]))
        self.cameras.train(mode)
        return torch.cat([state, images], dim=-1)

    def acting_state(self, batch: dict[str, Tensor]) -> Tensor:
        """The state s (B, S) that the prior, critics, planner and decoder read, from one normalized observation
        per env (the preprocessor's output): the state features and, with cameras, their encoded frames."""
        return self._concat_state(batch, expected_ndim=2)

    def _executed_skill(self) -> Tensor | None:
        """At a boundary reached through ``select_action``: the posterior mean of the last H steps as executed
        (tokens [s_{t-H+h}, a_{t-H+h}], h < H), if there were H. Otherwise (direct ``predict_action_chunk``
        calls) the latent chosen at the previous boundary, None at the first."""
        if self._steps_since_plan != self.config.action_steps:
            return self._last_z
        if len(self._executed) == self.config.horizon:  # select_action resets on batch-size changes
            states = torch.stack([s for s, _ in self._executed], dim=1)
            actions = torch.stack([a for _, a in self._executed], dim=1)
            return self._act("posterior", states, actions)
        return None  # the H steps before this boundary start before the episode: no previous skill

    def _push_context(self, state: Tensor, prev_skill: Tensor | None) -> dict[str, Tensor]:
        """Append the current chunk boundary's record; returns the (B, L, ...) planner inputs: the records H
        steps apart, ending with this one (every record when all H actions of a chunk are executed)."""
        c = self.config
        stride = c.horizon // c.action_steps
        b, length = state.shape[0], (c.planner_context - 1) * stride + 1
        if self._ctx is not None and self._ctx["states"].device != state.device:
            self._ctx = {k: v.to(state.device) for k, v in self._ctx.items()}
        if self._ctx is None or self._ctx["states"].shape[:2] != (b, length):
            dev = state.device
            self._ctx = {
                "states": torch.zeros(b, length, self.state_dim, device=dev),
                "prev": torch.zeros(b, length, c.latent_dim, device=dev),
                "has_prev": torch.zeros(b, length, dtype=torch.bool, device=dev),
                "pad": torch.ones(b, length, dtype=torch.bool, device=dev),
                "rtg": torch.zeros(b, length, device=dev),
            }
            prev_skill = None
        ctx = {k: torch.roll(v, shifts=-1, dims=1) for k, v in self._ctx.items()}
        ctx["states"][:, -1] = state
        ctx["pad"][:, -1] = False
        if prev_skill is not None:
            ctx["prev"][:, -1] = prev_skill.to(state.device)
            ctx["has_prev"][:, -1] = True
        else:
            ctx["has_prev"][:, -1] = False
        # As in training, the oldest token of the window never sees its previous skill.
        ctx["has_prev"][:, 0] = False
        if c.use_rtg:
            ctx["rtg"][:, -1] = self.critic.v(state)
        self._ctx = ctx
        return ctx if stride == 1 else {k: v[:, ::stride] for k, v in ctx.items()}

    def _warn_untrained_stage2(self) -> None:
        """Once per policy: acting before stage 2 trained means a random critic and planner choose the skills."""
        if self._warned_untrained_stage2 or self.training:
            return
        self._warned_untrained_stage2 = True
        done, start = int(self.train_step), self.config.stage1_steps
        if done <= start:
            logger.warning(
                "GRALP IS ACTING WITH AN UNTRAINED CRITIC AND PLANNER: this model trained %d steps and stage 2 "
                "(critics, planner) starts after step %d, so the planner's proposals and CEM's ranking are random. "
                "Train for stage1_steps + stage2_steps = %d steps (lerobot-train --steps).",
                done, start, start + self.config.stage2_steps,
            )

    def _warn_past_schedule(self) -> None:
        total = self.config.stage1_steps + self.config.stage2_steps
        if not self._warned_past_schedule and int(self.train_step) > total:
            logger.warning(
                "GRALP trained past stage1_steps + stage2_steps = %d; stage 2 continues. Set lerobot-train "
                "--steps to stage1_steps + stage2_steps to follow the planned schedule.", total
            )
            self._warned_past_schedule = True
