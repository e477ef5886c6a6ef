"""GralpConfig: every hyper-parameter of GRALP, grouped as the paper's stages are.

Section numbers and equations refer to the GRALP paper (``docs/method.md`` summarises it). Where the
paper leaves a choice open, the field's entry says which source the default follows: "paper", "authors'
code" (talhazaidi13/GRALP) or "ours" (chosen here, with the reason).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from lerobot.configs import FeatureType, NormalizationMode, PreTrainedConfig
from lerobot.utils.constants import ACTION, OBS_ENV_STATE, OBS_STATE

from .cdae import DECODE_AGGREGATES
from .critics import CQL_ESTIMATORS, PROPOSAL_SOURCES, SUPPORT_TEST_ESTIMATORS
from .optim import GralpAdamConfig, GralpSchedulerConfig

#: Camera backbones and poolings (:mod:`lerobot_gralp.vision`).
BACKBONES = ("small_conv", "resnet18")
POOLINGS = ("spatial_softmax", "mean")


def default_action_steps(horizon: int) -> int:
    """``n_action_steps=None``: half of each H-step chunk when H is even (a replan halfway through each skill),
    the whole chunk otherwise (H = 1 included)."""
    return horizon // 2 if horizon % 2 == 0 else horizon


#: Fields that change only how a trained policy acts, not its weights (``GralpPolicy.set_acting``).
ACTING_FIELDS = frozenset({"use_cem", "cem_iterations", "cem_population", "cem_elite_fraction", "cem_min_std",
                           "planner_min_component_weight", "decode_starts", "decode_aggregate", "traced_acting",
                           "n_action_steps"})

#: Fields that stage 1 never reads (critics, planner, CEM, their schedule): models that differ only in these
#: can share one trained CDAE (``scripts/sweep.py`` does).
STAGE2_FIELDS = ACTING_FIELDS | frozenset({
    "critic_hidden_dim", "critic_layers", "discount", "expectile", "value_target", "cql_alpha", "cql_estimator",
    "cql_temperature", "cql_num_samples", "cql_noise_std", "cql_proposal_sources", "cql_support_width",
    "cql_support_state_width", "target_update_tau",
    "reward_scale", "episode_end", "reward_from", "planner_layers", "planner_heads", "planner_dim",
    "planner_dropout", "planner_components", "use_rtg", "awr_temperature", "awr_weight_clip", "planner_kl_weight",
    "use_cql", "stage2_steps", "critic_lr", "planner_lr",
})


def _check(cond: bool, name: str, allowed: str, value) -> None:
    if not cond:
        raise ValueError(f"GralpConfig.{name} must be {allowed}; got {value!r}")


@PreTrainedConfig.register_subclass("gralp")
@dataclass
class GralpConfig(PreTrainedConfig):
    """Configuration of :class:`~lerobot_gralp.modeling_gralp.GralpPolicy`.

    Inputs and outputs (LeRobot conventions):
        ``observation.state`` is required; ``observation.environment_state`` and cameras
        (``observation.images.*``, or ``observation.image`` for one camera) are used when present: the states and
        one feature vector per camera (:mod:`lerobot_gralp.vision`) are concatenated into the planning state ``s``
        that every module reads.
        ``action`` is the only output.

        normalization_mapping: LeRobot normalization per feature type. States are standardised; actions
            are mapped to [-1, 1] (MIN_MAX), the range the diffusion decoder clips its samples to; images are
            standardised per channel (MEAN_STD) as LeRobot's diffusion and ACT do (lerobot-train's
            ``--dataset.use_imagenet_stats``, on by default, puts ImageNet's statistics there).
        state_std_floor: lower bound on the standard deviation that MEAN_STD standardization of
            ``observation.state`` / ``observation.environment_state`` divides by, in the features' own units
            (applied to the dataset statistics when the processors are built, so the checkpoint's saved
            statistics carry it). A dimension that is nearly constant in the demonstrations (scripted Lift: the
            end-effector quaternion's x, std 5e-4) is otherwise magnified ~2000x, and the small drift of a
            rollout off the demonstrations becomes an input far outside the training range. 0.01 was chosen on
            clean Lift's validation seeds among 0, 0.003, 0.01, 0.02, 0.05 (docs/RESULTS.md, "Input
            normalization"); 0 turns it off (LeRobot's plain standardization).
        ignore_image_features: drop ``observation.images.*`` inputs: the policy is then exactly the state-only
            one (its weights, losses and actions do not depend on the cameras).

    Cameras (``observation.images.*``, :mod:`lerobot_gralp.vision`; trained in stage 1 with the CDAE, frozen
        with it in stage 2; docs/method.md, "Cameras"):
        vision_backbone: ``"small_conv"`` (ours, default: four 3x3 convolutions of 32 channels, strides 2, 2, 2,
            1, about 6.4M multiply-adds per 76x76 crop, sized for CPUs) or ``"resnet18"`` (torchvision's, as LeRobot's
            diffusion and ACT use).
        pretrained_backbone_weights: a local file with a torchvision ``resnet18`` state dict to start from
            (nothing is downloaded); None trains from scratch. Only with ``vision_backbone="resnet18"``.
        use_group_norm: replace the ResNet's BatchNorm with GroupNorm (LeRobot diffusion's default); must be
            False with pretrained weights, whose BatchNorm statistics GroupNorm would discard.
        resize_shape: (height, width) every frame is resized to (bilinear, antialiased: torchvision's ``resize``, as
            LeRobot's diffusion ``resize_shape``) before it is cropped, in training and when acting; None (default)
            takes frames at the size the policy was trained on and refuses others. Set it when the env renders
            larger frames than the dataset stores (LeRobot's ``metaworld`` env renders 480x480; ``gralp-collect
            metaworld`` stores them resized with the same function, so training and acting see the same pixels up to
            uint8 rounding and the video codec).
        crop_shape: (height, width) of the crop each frame is cut to: random (one offset per frame) while stage 1
            trains when ``crop_is_random``, centred in stage 2 and when acting. None uses the whole frame. Ours:
            (76, 76) of 84x84 frames (LeRobot diffusion crops 84 of 96).
        crop_is_random: random crops as augmentation in stage 1 (else the centre crop always).
        image_pooling: ``"spatial_softmax"`` (keypoints, as LeRobot's diffusion) or ``"mean"`` (global
            average pooling, as a ResNet's head).
        spatial_softmax_num_keypoints: keypoints of the spatial softmax (LeRobot diffusion: 32).
        vision_feature_dim: size of each camera's feature vector in s.
        separate_camera_encoders: one encoder per camera instead of one shared by all cameras (which then
            must have the same shape).

    CDAE, stage 1 (Sec. 3.2-3.3, Eq. 2-7):
        horizon: skill length H: each latent z decodes into H actions and the critics bootstrap from
            s_{t+H}. Paper: 8 or 12 by domain; H=1 is the Table 2 ablation.
        latent_dim: size of z. Authors' code: 16.
        encoder_layers / encoder_hidden_dim: GRU posterior q(z|tau) over the segment's (s_t, a_t) tokens.
            Paper: 2 layers, hidden 256.
        prior_hidden_dim / prior_layers: MLP of the state prior p(z|s) (Gaussian).
        decoder_hidden_dim / decoder_blocks: width and number of FiLM residual blocks of the noise
            predictor eps(a_k, k, s, z); the chunk of H actions is denoised jointly.
        film_embed_dim: size of the (k, s, z) conditioning embedding that produces FiLM's gamma and beta.
        num_train_timesteps: diffusion steps K of the forward process (Eq. 2). Authors' code: 5. Measured
            here on scripted Lift after 800 steps: 5 steps decode with a third of the action error of the
            usual 100 (with 10 DDIM steps), since the short chain is learnt much faster.
        num_inference_steps: deterministic DDIM steps used to decode a latent at acting time (= K here).
        decode_starts: number M of fixed N(0, I) starting points whose deterministic DDIM decodes are averaged
            into one chunk (ours; the paper only asks for a deterministic decode). Where z does not pin the chunk
            down (noisy data), one draw adds the same offset to every chunk; averaging M chains shrinks it, at M
            times the decode cost. 32 (default), chosen on validation seeds with the capped Z-force (mixed Lift
            85% with 32 starts against 0% with 1, docs/RESULTS.md, "Mixed Lift: the uncapped Z-force barrier");
            1 decodes from a single fixed draw, a chunk boundary in half the time ("Acting speed"). It can be
            changed at evaluation time (``lerobot-eval --policy.decode_starts=1``) as the starts are fixed draws,
            not weights.
        decode_aggregate: how the M chains become one chunk: ``"mean"`` (default), the decoder's mean chunk, or
            ``"mode"`` (ours), the mode of their density around the mean, by mean shift from it
            (``cdae.chains_mode``): where the chains of a latent split into groups (a latent between two skills),
            the mean lies between them, off the data's support, and the mode is the mean of the group around it;
            where they form one cloud, it stays near the mean. An acting-time setting
            (``lerobot-eval --policy.decode_aggregate=mode``), also used by ``gralp-diagnose``'s decode errors.
            Measured: docs/method.md, "The decode's mode".
        beta_schedule: ``diffusers`` beta schedule name. Authors' code: cosine
            (``squaredcos_cap_v2``).
        state_dropout: p_drop, probability of zeroing s in the decoder's FiLM input (Sec. 3.3). The paper gives
            no value; ours: 0.3.
        zforce_weight: lambda of the Z-force barrier in Eq. 7.
        zforce_eps: epsilon inside -log(||d pi_low / d z|| + eps) (Eq. 6).
        zforce_max_norm: cap of the Jacobian norm inside the log, where the barrier stops pushing (the
            authors' code clamps it). 2.0 (default): uncapped (None, Eq. 6 as written) the Jacobian norm grows to
            23-35 on the RoboSuite data and GRALP stops imitating noisy demonstrations (docs/method.md,
            "Z-force bound"); capped, it stays near 3.
        beta_kl: weight of KL(q(z|tau) || p(z|s)) in Eq. 7 (summed over latent dims, averaged over the
            batch). Authors' code ramps 5e-4 -> 4e-2; ours: a constant in that range.
        latent_min_std: floor of the posterior / prior / planner standard deviations (authors: 0.005).

    Critics, stage 2 (Sec. 3.4, Eq. 8-11):
        critic_hidden_dim / critic_layers: width and number of linear layers of each of Q1, Q2 and V, counting
            the first layer, which the three share (the trunk). Paper: 3-layer MLPs of width 256 sharing a
            representation.
        discount: gamma; the H-step target is y = sum_h gamma^h r_{t+h} + gamma^H V(s_{t+H}) (Eq. 8).
        expectile: tau of the expectile regression of V towards min(Q1, Q2) (Eq. 11, Algorithm 1 l.14). Ours:
            0.7, IQL's value for manipulation (the authors' code regresses V with MSE, i.e. 0.5).
        value_target: what V(s) is expectile-regressed towards (Eq. 11, Algorithm 1 l.14). ``"q"`` (default):
            min(Q1, Q2) of the target critic at the data latent, as IQL. ``"y"``: the H-step target
            y = R + gamma^H V(s_{t+H}) itself, the quantity Eq. 9 defines Q(s, z) as: the conservative term's
            effect on Q then never enters the bootstrap, but the expectile is taken of a noisier quantity, and on
            mixed-quality data V came out optimistic (docs/method.md, "The conservative critic").
        cql_alpha: alpha of the latent CQL penalty E_mu[Q] - E_D[Q] (Eq. 10). Authors' code: 2 (with the mean
            estimator); ours: 0.3 with the soft maximum at T = 0.02, chosen on validation data so that Q on
            held-out data stays a calibrated return while off-support latents score below it (docs/method.md,
            "The conservative critic"). Each backup lifts Q(s, z_D) by up to alpha (1 - p_D) and V carries that
            into the next target, so the excess can compound by up to 1 / (1 - gamma^H).
        cql_estimator: how E_mu[Q] is estimated from the proposal samples (``critics.conservative_gap``).
            ``"logsumexp"`` (default): CQL(H)'s soft maximum over the proposals and the dataset latent.
            ``"mean"``: the literal average of Eq. 10, which pushes Q(s, z_D) up by alpha at every backup.
            ``"logsumexp_detached"``, ``"hinge"``, ``"hinge_value"``: the gap over the proposals only (Q(s, z_D)
            detached), measured to drag Q on the data far below its return; kept for the comparison.
        cql_temperature: temperature T of the soft maximum, in units of Q (i.e. of reward_scale * reward). The push
            on Q(s, z_D) fades once z_D beats the proposals by about T ln(M (1 - p_D) / p_D): at T = 0.1 that is
            half the return range of 0/1 rewards, at 0.02 (ours) a tenth.
        cql_num_samples: latents drawn per state from each proposal source of mu(z) that
            ``cql_proposal_sources`` names (default all three): Gaussian perturbations of the encoder latent,
            samples of the state prior p(z|s) (local variations of dataset skills at s) and samples of the
            proposal head.
        cql_noise_std: std of the Gaussian perturbations of encoder latents (ours: 0.5, about the spread of
            the posterior latents on the RoboSuite data).
        cql_proposal_sources: which of the three sources of mu(z) are drawn (``critics.PROPOSAL_SOURCES``), in
            that order: ``"perturbed"`` (z_D + noise), ``"prior"`` (p(z|s)), ``"head"`` (the proposal head).
            Default all three, as Sec. 3.4. Fewer sources were measured not to undo the soft maximum's compression
            of several skills at one state (docs/method.md, "Known limit: several modes") on the ring bandit
            (docs/RESULTS.md, "Ring bandit"): with the perturbations of std 0.5 the skills stay as close as with
            all three, and narrower ones leave the latents far from the data unranked.
        cql_support_width: width, in latent units, of the support test of the conservative term
            (``critics.support_closeness``): a proposal whose kernel closeness d to the batch's data latents at
            states near the sample's (within about ``cql_support_state_width``) exceeds 1/2 is taken as on the
            data's support and left out (of the soft maximum; a hinge term of 0), so another skill the data show
            at s is not pushed down against this sample's reference (its data latent; V(s) for ``"hinge_value"``),
            while a proposal off the support still is.
            ``None`` (default): every proposal counts (Eq. 10). With every ``cql_estimator`` but ``"mean"``.
            Measured on the ring bandit (docs/RESULTS.md, "Ring bandit"); kept for the comparison.
        cql_support_state_width: width of the state kernel of that test, in units of the state features the
            critic reads (the normalised state, and camera features where there are cameras).
        target_update_tau: Polyak rate of the target critic, applied in ``update()``. Ours: 0.05 (IQL's 0.005
            lags ~200 steps per H-step backup: at the quickstart budgets values had not propagated to the start
            of the episodes, docs/method.md); for runs of 100k steps and more a smaller rate is also fine.
        reward_scale: multiplies ``next.reward`` before it enters the targets.
        reward_from: where stage 2's reward comes from. ``"dataset"`` (default): ``next.reward``.
            ``"success"``: a sparse reward 1 on the last frame of each episode with a ``next.success`` frame,
            that episode ending in a terminal state there, and 0 and a time-out for the others (for data
            recorded with success flags and no reward). ``"episode_end"``: every episode is a successful
            demonstration, reward 1 and terminal on its last frame (reward-free demonstrations: the critic
            then values progress towards the end of a demo, docs/method.md). Both replace ``episode_end``.
        episode_end: how a segment that runs past the last frame of its episode is bootstrapped.
            ``"auto"`` reads from the dataset whether each episode ended in a terminal state
            (``next.done`` on its last frame: no bootstrap) or a time-out (bootstrap from the last
            state); ``"terminal"`` / ``"timeout"`` force one answer for every episode.
        drop_n_last_frames: frames at the end of each episode that the LeRobot sampler never starts a
            sample at. 0 (ours): segments reaching the end are kept, padded and masked, because with
            sparse rewards the final segments are the ones that carry the reward.

    Planner, stage 2 (Sec. 3.4, Eq. 11-12):
        planner_layers / planner_heads / planner_dim: causal Transformer size. Paper: 8 layers, 8 heads.
        planner_context: number of chunk boundaries the planner sees (its tokens): the current state and
            the previous ``planner_context - 1`` chunk-boundary states with the skills executed between
            them. The dataset window therefore spans ``(planner_context - 1) * H`` frames of history.
        planner_dropout: dropout inside the Transformer.
        planner_components: number of Gaussians in the planner's output. 1 (default) is the paper's Gaussian;
            K > 1 a mixture of K (:mod:`lerobot_gralp.planner`) for data with several distinct skills at a state,
            where one Gaussian's mean falls between them: CEM then runs inside each component and keeps the
            best (:func:`lerobot_gralp.cem.mixture_cem_refine`), and the planner's KL terms use the mixture's
            closed-form upper bound.
        use_rtg: add a return-to-go token input. At training time it is the chunk's H-step target y
            (Eq. 8), at acting time the critic's V(s) (an upper expectile of the returns the data reaches
            from s), so the planner is asked for better-than-average skills.
        awr_temperature: tau in w = exp(A / tau) (Eq. 12), in units of Q. Authors' code: 2.0 on dense-reward
            D4RL tasks; ours: 0.3 for sparse 0/1 rewards, where Q lies in [0, 1] (scale dense rewards with
            ``reward_scale`` so Q stays O(1)).
        awr_weight_clip: upper clip of the AWR weights.
        planner_kl_weight: weight of the KL of the planner Gaussian towards the frozen state prior
            p(z|s), the "behaviour distribution" of Eq. 12 (the paper gives no value; ours: 0.01).

    CEM at acting time (Sec. 3.4):
        use_cem: refine the planner Gaussian with CEM scored by min(Q1, Q2). False is the paper's
            "Critic Ignore" ablation: the planner mean (a mixture planner's heaviest component's) is decoded
            directly.
        cem_iterations: CEM rounds. Paper: 3.
        cem_population: latents sampled per round (per env). Authors' code: 256; ours: 64.
        cem_elite_fraction: fraction of the population refitted as the next Gaussian. Authors' code: 0.2;
            ours: 0.1.
        cem_min_std: floor of the CEM standard deviation.
        planner_min_component_weight: with ``planner_components`` > 1, the smallest mixing weight of a component
            CEM may choose (the heaviest one always may): unused components sit where no data pulled them.
        n_action_steps: actions executed from each decoded chunk before the next chunk boundary (LeRobot's
            name, as in ACT and diffusion). A value below H replans every ``n_action_steps`` steps with the H-step
            skill still scored and decoded whole (receding horizon); it must divide H, so that the planner's
            context tokens, H steps apart as in training, are earlier chunk boundaries, each with the posterior
            of the H steps executed before it. None (default) resolves to H/2 when H is even, else H (4 at
            H = 8, chosen on validation seeds with the two settings above); H executes whole chunks, as the paper
            does. It can be set at evaluation time (``lerobot-eval --policy.n_action_steps=8``).
        traced_acting: run the chunk boundary's modules (the posterior of the executed chunk, planner, CEM,
            DDIM decode) as TorchScript traces, one per batch size, made on first use
            (:mod:`lerobot_gralp.traced`): the same operations and actions, a chunk boundary in about two thirds
            of the eager time on a CPU at batch 1. False runs them eagerly.

    Ablations (Table 2): ``use_zforce`` (W/O Z-force), ``use_state_dropout`` (W/O State Dropout), both
    False (W/O Both), ``use_cql`` (W/O CQL), ``use_cem`` (Critic Ignore), ``horizon=1`` (H=1).

    Schedule:
        stage1_steps: optimizer steps of stage 1 (CDAE). From step ``stage1_steps`` on, the CDAE is frozen
            and stage 2 trains the critics, the proposal head and the planner. LeRobot's ``--steps`` is
            the total: set it to ``stage1_steps + stage2_steps``. The step counter is a model buffer, so it
            is checkpointed and ``--resume`` continues in the right stage.
        stage2_steps: planned optimizer steps of stage 2; a warning is logged once if training runs past
            ``stage1_steps + stage2_steps`` (stage 2 simply continues).
        cdae_lr / critic_lr / planner_lr: Adam learning rates of the three parameter groups. Authors' code:
            1e-4 throughout; ours: 3e-4 for the CDAE and critics (short CPU runs), 1e-4 for the planner.
        grad_clip_norm: gradient-norm clip of each parameter group (CDAE, critics, planner + proposal head),
            applied by GRALP's optimizer preset (``lerobot_gralp.optim.GroupClippedAdam``) in place of
            lerobot-train's global clip, so that the planner's large AWR gradients (norms 100-500) do not scale
            down the critic's (1-5).
    """

    # ---- inputs / outputs ------------------------------------------------------------------
    n_obs_steps: int = 1
    normalization_mapping: dict[str, NormalizationMode] = field(
        default_factory=lambda: {
            "VISUAL": NormalizationMode.MEAN_STD,
            "STATE": NormalizationMode.MEAN_STD,
            "ENV": NormalizationMode.MEAN_STD,
            "ACTION": NormalizationMode.MIN_MAX,
        }
    )
    state_std_floor: float = 0.01
    ignore_image_features: bool = False

    # ---- cameras ---------------------------------------------------------------------------
    vision_backbone: str = "small_conv"
    pretrained_backbone_weights: str | None = None
    use_group_norm: bool = True
    resize_shape: tuple[int, int] | None = None
    crop_shape: tuple[int, int] | None = (76, 76)
    crop_is_random: bool = True
    image_pooling: str = "spatial_softmax"
    spatial_softmax_num_keypoints: int = 32
    vision_feature_dim: int = 64
    separate_camera_encoders: bool = False

    # ---- CDAE (stage 1) --------------------------------------------------------------------
    horizon: int = 8
    latent_dim: int = 16
    encoder_layers: int = 2
    encoder_hidden_dim: int = 256
    prior_hidden_dim: int = 256
    prior_layers: int = 2
    decoder_hidden_dim: int = 512
    decoder_blocks: int = 3
    film_embed_dim: int = 128
    num_train_timesteps: int = 5
    num_inference_steps: int = 5
    decode_starts: int = 32
    decode_aggregate: str = "mean"
    beta_schedule: str = "squaredcos_cap_v2"
    state_dropout: float = 0.3
    zforce_weight: float = 0.01
    zforce_eps: float = 1e-3
    zforce_max_norm: float | None = 2.0
    beta_kl: float = 0.005
    latent_min_std: float = 0.005

    # ---- critics (stage 2) -----------------------------------------------------------------
    critic_hidden_dim: int = 256
    critic_layers: int = 3
    discount: float = 0.99
    expectile: float = 0.7
    value_target: Literal["q", "y"] = "q"
    cql_alpha: float = 0.3
    cql_estimator: Literal["hinge", "hinge_value", "logsumexp", "logsumexp_detached", "mean"] = "logsumexp"
    cql_temperature: float = 0.02
    cql_num_samples: int = 4
    cql_noise_std: float = 0.5
    cql_proposal_sources: tuple[str, ...] = PROPOSAL_SOURCES
    cql_support_width: float | None = None
    cql_support_state_width: float = 0.1
    target_update_tau: float = 0.05
    reward_scale: float = 1.0
    episode_end: Literal["auto", "terminal", "timeout"] = "auto"
    reward_from: Literal["dataset", "success", "episode_end"] = "dataset"
    drop_n_last_frames: int = 0

    # ---- planner (stage 2) -----------------------------------------------------------------
    planner_layers: int = 8
    planner_heads: int = 8
    planner_dim: int = 128
    planner_context: int = 4
    planner_dropout: float = 0.1
    planner_components: int = 1
    use_rtg: bool = False
    awr_temperature: float = 0.3
    awr_weight_clip: float = 100.0
    planner_kl_weight: float = 0.01

    # ---- CEM (acting) ----------------------------------------------------------------------
    use_cem: bool = True
    cem_iterations: int = 3
    cem_population: int = 64
    cem_elite_fraction: float = 0.1
    cem_min_std: float = 0.05
    planner_min_component_weight: float = 0.05
    n_action_steps: int | None = None
    traced_acting: bool = True

    # ---- ablation switches (Table 2) ---------------------------------------------------------
    use_zforce: bool = True
    use_state_dropout: bool = True
    use_cql: bool = True

    # ---- schedule --------------------------------------------------------------------------
    stage1_steps: int = 20_000
    stage2_steps: int = 20_000
    cdae_lr: float = 3e-4
    critic_lr: float = 3e-4
    planner_lr: float = 1e-4
    grad_clip_norm: float = 10.0

    def __post_init__(self) -> None:
        super().__post_init__()
        positive_ints = [
            "horizon", "latent_dim", "encoder_layers", "encoder_hidden_dim", "prior_hidden_dim",
            "prior_layers", "decoder_hidden_dim", "decoder_blocks", "film_embed_dim", "num_train_timesteps",
            "num_inference_steps", "decode_starts", "critic_hidden_dim", "critic_layers", "cql_num_samples",
            "planner_layers", "planner_heads", "planner_dim", "planner_context", "planner_components",
            "cem_iterations", "cem_population", "spatial_softmax_num_keypoints", "vision_feature_dim",
        ]
        for name in positive_ints:
            value = getattr(self, name)
            _check(isinstance(value, int) and value >= 1, name, "an integer >= 1", value)
        _check(self.n_obs_steps == 1, "n_obs_steps", "1 (history enters through planner_context)",
               self.n_obs_steps)
        _check(self.critic_layers >= 2, "critic_layers", "an integer >= 2 (the shared trunk layer and an output layer)",
               self.critic_layers)
        _check(self.num_inference_steps <= self.num_train_timesteps, "num_inference_steps",
               f"<= num_train_timesteps ({self.num_train_timesteps})", self.num_inference_steps)
        _check(self.decode_aggregate in DECODE_AGGREGATES, "decode_aggregate", f"one of {DECODE_AGGREGATES}",
               self.decode_aggregate)
        _check(self.beta_schedule in ("linear", "scaled_linear", "squaredcos_cap_v2"), "beta_schedule",
               "one of 'linear', 'scaled_linear', 'squaredcos_cap_v2'", self.beta_schedule)
        for name in ("state_dropout", "planner_dropout"):
            value = getattr(self, name)
            _check(0.0 <= value < 1.0, name, "in [0, 1)", value)
        for name in ("discount", "expectile"):
            value = getattr(self, name)
            _check(0.0 < value < 1.0, name, "in (0, 1)", value)
        _check(0.0 < self.target_update_tau <= 1.0, "target_update_tau", "in (0, 1]", self.target_update_tau)
        _check(0.0 < self.cem_elite_fraction <= 1.0, "cem_elite_fraction", "in (0, 1]", self.cem_elite_fraction)
        _check(0.0 <= self.planner_min_component_weight < 1.0, "planner_min_component_weight", "in [0, 1)",
               self.planner_min_component_weight)
        for name in ("state_std_floor", "zforce_weight", "beta_kl", "cql_alpha", "cql_noise_std", "planner_kl_weight",
                     "cem_min_std", "grad_clip_norm"):
            value = getattr(self, name)
            _check(value >= 0.0, name, ">= 0", value)
        sources = self.cql_proposal_sources
        _check(len(sources) > 0 and len(set(sources)) == len(sources) and set(sources) <= set(PROPOSAL_SOURCES),
               "cql_proposal_sources", f"a non-empty subset of {PROPOSAL_SOURCES} without repeats", sources)
        self.cql_proposal_sources = tuple(s for s in PROPOSAL_SOURCES if s in sources)  # the documented order
        _check(self.cql_estimator in CQL_ESTIMATORS, "cql_estimator", f"one of {CQL_ESTIMATORS}", self.cql_estimator)
        _check(self.cql_support_width is None or self.cql_support_width > 0, "cql_support_width", "None or > 0",
               self.cql_support_width)
        _check(self.cql_support_width is None or self.cql_estimator in SUPPORT_TEST_ESTIMATORS,
               "cql_support_width", f"None with cql_estimator={self.cql_estimator!r} (the support test leaves "
               f"proposals out of the estimators {SUPPORT_TEST_ESTIMATORS})", self.cql_support_width)
        _check(self.cql_support_state_width > 0, "cql_support_state_width", "> 0", self.cql_support_state_width)
        for name in ("zforce_eps", "latent_min_std", "awr_temperature", "reward_scale", "cql_temperature", "cdae_lr",
                     "critic_lr", "planner_lr"):
            value = getattr(self, name)
            _check(value > 0.0, name, "> 0", value)
        _check(self.zforce_max_norm is None or self.zforce_max_norm > 0, "zforce_max_norm", "None or > 0",
               self.zforce_max_norm)
        _check(self.awr_weight_clip >= 1.0, "awr_weight_clip", ">= 1", self.awr_weight_clip)
        _check(self.planner_dim % self.planner_heads == 0, "planner_dim",
               f"divisible by planner_heads ({self.planner_heads})", self.planner_dim)
        _check(self.value_target in ("q", "y"), "value_target", "'q' or 'y'", self.value_target)
        _check(self.episode_end in ("auto", "terminal", "timeout"), "episode_end",
               "one of 'auto', 'terminal', 'timeout'", self.episode_end)
        _check(self.reward_from in ("dataset", "success", "episode_end"), "reward_from",
               "one of 'dataset', 'success', 'episode_end'", self.reward_from)
        _check(self.reward_from == "dataset" or self.episode_end == "auto", "episode_end",
               f"'auto' with reward_from={self.reward_from!r} (the derived reward decides the episode ends)",
               self.episode_end)
        _check(isinstance(self.stage1_steps, int) and self.stage1_steps >= 0, "stage1_steps",
               "an integer >= 0", self.stage1_steps)
        _check(isinstance(self.stage2_steps, int) and self.stage2_steps >= 0, "stage2_steps",
               "an integer >= 0", self.stage2_steps)
        n = self.n_action_steps
        _check(n is None or (isinstance(n, int) and 1 <= n <= self.horizon and self.horizon % n == 0),
               "n_action_steps", f"None or an integer in [1, horizon={self.horizon}] that divides the horizon", n)
        if n is None:  # stored resolved, so a saved config says what the policy executes
            self.n_action_steps = default_action_steps(self.horizon)
        _check(isinstance(self.drop_n_last_frames, int) and 0 <= self.drop_n_last_frames < self.horizon,
               "drop_n_last_frames", f"an integer in [0, horizon={self.horizon})", self.drop_n_last_frames)
        _check(self.vision_backbone in BACKBONES, "vision_backbone", f"one of {BACKBONES}", self.vision_backbone)
        _check(self.image_pooling in POOLINGS, "image_pooling", f"one of {POOLINGS}", self.image_pooling)
        for name in ("resize_shape", "crop_shape"):
            shape = getattr(self, name)
            _check(shape is None or (isinstance(shape, (tuple, list)) and len(shape) == 2
                                     and all(isinstance(v, int) and v >= 1 for v in shape)),
                   name, "None or (height, width), two integers >= 1", shape)
        if self.resize_shape is not None and self.crop_shape is not None:
            _check(all(c <= r for c, r in zip(self.crop_shape, self.resize_shape, strict=True)), "crop_shape",
                   f"None or within resize_shape {tuple(self.resize_shape)}", self.crop_shape)
        weights = self.pretrained_backbone_weights
        _check(weights is None or self.vision_backbone == "resnet18", "pretrained_backbone_weights",
               "None unless vision_backbone='resnet18'", weights)
        _check(self.pretrained_backbone_weights is None or not self.use_group_norm, "use_group_norm",
               "False with pretrained_backbone_weights (GroupNorm would discard the weights' BatchNorm statistics)",
               self.use_group_norm)
        action_mode = self.normalization_mapping.get("ACTION")
        _check(action_mode is NormalizationMode.MIN_MAX, "normalization_mapping['ACTION']",
               "MIN_MAX (the DDIM decoder clips samples to [-1, 1])", action_mode)

    # ---- LeRobot hooks -----------------------------------------------------------------------
    def get_optimizer_preset(self) -> GralpAdamConfig:
        # Per-group learning rates come from GralpPolicy.get_optim_params(); this lr is the fallback. The clip is
        # per parameter group (lerobot_gralp.optim), LeRobot's global one is off.
        return GralpAdamConfig(lr=self.cdae_lr, grad_clip_norm=0.0, group_clip_norm=self.grad_clip_norm)

    def get_scheduler_preset(self) -> GralpSchedulerConfig:
        # One LR scheduler spans both stages: constant rates suit both, and building it checks --steps.
        return GralpSchedulerConfig(stage1_steps=self.stage1_steps, stage2_steps=self.stage2_steps)

    def validate_features(self) -> None:
        if OBS_STATE not in self.input_features:
            raise ValueError(
                f"GRALP needs '{OBS_STATE}' among the input features; got {sorted(self.input_features)}"
            )
        for key, ft in self.input_features.items():
            if ft.type is FeatureType.VISUAL:
                if self.ignore_image_features:
                    continue
                if len(ft.shape) != 3:
                    raise ValueError(f"image feature '{key}' must have shape (C, H, W); got {tuple(ft.shape)}")
                crop = self.crop_shape
                if crop is not None and self.resize_shape is None and (crop[0] > ft.shape[1] or crop[1] > ft.shape[2]):
                    raise ValueError(
                        f"GralpConfig.crop_shape {tuple(self.crop_shape)} does not fit in image feature '{key}' "
                        f"{tuple(ft.shape)} (C, H, W); pass a smaller --policy.crop_shape or --policy.crop_shape=null"
                    )
            elif key not in (OBS_STATE, OBS_ENV_STATE):
                raise ValueError(
                    f"GRALP uses '{OBS_STATE}', optionally '{OBS_ENV_STATE}' and cameras 'observation.images.*'; "
                    f"it cannot use input feature '{key}' ({ft.type.value}, shape {tuple(ft.shape)})"
                )
            elif len(ft.shape) != 1:
                raise ValueError(f"'{key}' must be a flat vector; got shape {tuple(ft.shape)}")
        shapes = {tuple(self.input_features[k].shape) for k in self.image_keys}
        if self.resize_shape is not None:  # every camera reaches the encoder at resize_shape
            shapes = {(shape[0], *self.resize_shape) for shape in shapes}
        if len(shapes) > 1 and not self.separate_camera_encoders:
            raise ValueError(f"cameras {self.image_keys} have different shapes {sorted(shapes)}; one shared encoder "
                             "needs one shape: pass --policy.separate_camera_encoders=true")
        if ACTION not in self.output_features or len(self.output_features) != 1:
            raise ValueError(f"GRALP outputs exactly '{ACTION}'; got output features {sorted(self.output_features)}")
        if len(self.output_features[ACTION].shape) != 1:
            raise ValueError(f"'{ACTION}' must be a flat vector; got shape {tuple(self.output_features[ACTION].shape)}")

    @property
    def state_keys(self) -> list[str]:
        """The observation keys concatenated (in this order) into the planning state s."""
        return [k for k in (OBS_STATE, OBS_ENV_STATE) if k in self.input_features]

    @property
    def image_keys(self) -> list[str]:
        """The camera keys whose features join the planning state s (after the state keys, in this order)."""
        if self.ignore_image_features:
            return []
        return [k for k, ft in self.input_features.items() if ft.type is FeatureType.VISUAL]

    @property
    def action_steps(self) -> int:
        """Actions executed per chunk boundary: ``n_action_steps`` (resolved by ``__post_init__``)."""
        return default_action_steps(self.horizon) if self.n_action_steps is None else self.n_action_steps

    @property
    def history_frames(self) -> int:
        """Frames of history in the dataset window: (planner_context - 1) chunks of H frames."""
        return (self.planner_context - 1) * self.horizon

    @property
    def observation_delta_indices(self) -> list[int]:
        # Past chunks for the planner context, the current segment, and the successor s_{t+H}.
        return list(range(-self.history_frames, self.horizon + 1))

    @property
    def action_delta_indices(self) -> list[int]:
        return list(range(-self.history_frames, self.horizon))

    @property
    def reward_offsets(self) -> list[int]:
        """Frame offsets of the rewards of every segment in the window (each context position is also a
        critic transition)."""
        return list(range(-self.history_frames, self.horizon))

    @property
    def reward_delta_indices(self) -> list[int] | None:
        # Only read from the dataset with reward_from="dataset"; otherwise derived from episode bounds.
        return self.reward_offsets if self.reward_from == "dataset" else None
