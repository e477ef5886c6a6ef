"""Stage 1 of GRALP: the Conditional Diffusion AutoEncoder (CDAE), Sec. 3.2-3.3 of the paper.

* :class:`GRUPosterior` q_phi(z | tau): a GRU over the segment's (s_{t+h}, a_{t+h}) tokens.
* :class:`StatePrior` p_omega(z | s): regularises the posterior (KL in Eq. 7) and proposes latents.
* :class:`FiLMDenoiser` eps_theta(a_k, k, s, z): predicts the noise of a whole H-step action chunk; the
  diffusion step k, the state s and the latent z enter through FiLM (Eq. 4), with state dropout.
* :class:`CDAE` ties them to a ``diffusers`` DDIM scheduler: noising for the training loss (Eq. 2, 5) and
  the deterministic DDIM decode used at acting time.

Losses, one function per equation: :func:`diffusion_loss` (Eq. 5), :func:`zforce_loss` (Eq. 6),
:func:`kl_loss` (the KL term of Eq. 7).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F  # noqa: N812
from torch import Tensor, nn
from torch.distributions import Independent, kl_divergence

from .nn_utils import Mish, gaussian_head, mlp


def fixed_starts(m: int, horizon: int, action_dim: int) -> Tensor:
    """M fixed draws of N(0, I), shape (M, H, A), from torch's CPU generator seeded with 0."""
    return torch.randn(m, horizon, action_dim, generator=torch.Generator().manual_seed(0))


#: the aggregations of a decode's M chains into one chunk (``decode_aggregate``)
DECODE_AGGREGATES = ("mean", "mode")
#: fixed number of mean-shift steps of ``chains_mode`` (fixed, so the decode traces; it converges in a few)
MODE_SHIFT_STEPS = 20


def chains_mode(chains: Tensor, steps: int = MODE_SHIFT_STEPS) -> Tensor:
    """The mode of the chains' density around their mean: mean shift from the mean, (N, M, H, A) -> (N, H, A).

    The mean of the chains is the decoder's mean chunk; where the chains split into groups (z between two
    skills of the data), it lies between them, off the data's support. Mean shift with a Gaussian kernel
    m <- sum_i w_i x_i / sum_i w_i, w_i = exp(-||x_i - m||^2 / (2 h^2)), run from the mean, climbs to the
    density mode whose basin holds the mean: the weighted mean of the group around it, which is not always the
    largest group. The bandwidth h^2 is, per sample, the median (the lower middle value for an even M) over the
    chains of the squared distance to their k-th nearest other chain, k = ceil(M / 4): a group's own spread as
    long as it holds more than k chains. Where the chains are one cloud in many dimensions (noise about one
    chunk; a chunk has H * A of them) every chain lies at about the same distance from the mean, the weights
    stay near-uniform, and the result stays near the mean with its averaging; in two or three dimensions
    it moves further from the mean. Chains placed symmetrically about a point (one cloud, or two equal groups)
    keep it at that point, the mean; two chains always give their mean. Deterministic; one chain is returned as
    it is. Computed in float32 at least, with the pairwise distances taken directly (not through the matrix
    product ``torch.cdist`` uses for many chains, whose rounding, TF32 included, can swamp a tight cloud's
    spread).
    """
    n, m = chains.shape[:2]
    if m == 1:
        return chains[:, 0]
    x = chains.flatten(2)
    x = x.float() if x.dtype in (torch.float16, torch.bfloat16) else x  # (N, M, D)
    h2 = chains_bandwidth(x)
    mode = x.mean(dim=1)
    for _ in range(steps):
        w = torch.softmax(-(x - mode.unsqueeze(1)).pow(2).sum(-1) / (2 * h2.unsqueeze(-1)), dim=-1)  # (N, M)
        mode = torch.einsum("nm,nmd->nd", w, x)
    return mode.view(n, *chains.shape[2:]).to(chains.dtype)


def chains_bandwidth(x: Tensor) -> Tensor:
    """:func:`chains_mode`'s squared bandwidth per sample, (N, M, D) -> (N,), M >= 2: the median (the lower middle
    value for an even M) over the chains of the squared distance to their k-th nearest other chain, k = ceil(M / 4),
    at least the dtype's smallest positive number."""
    d2 = (x.unsqueeze(2) - x.unsqueeze(1)).pow(2).sum(-1)  # (N, M, M), exact zeros on the diagonal
    k = -(-x.shape[1] // 4)  # the k-th nearest other chain is column k of the sorted row (column 0: itself)
    return d2.sort(dim=-1).values[..., k].median(dim=-1).values.clamp(min=torch.finfo(x.dtype).tiny)


class GRUPosterior(nn.Module):
    """q_phi(z | tau) over the tokens x_h = [s_{t+h}, a_{t+h}], h = 0..H-1.

    Tokens past the end of the episode (LeRobot repeats the last frame there) are not read: the
    posterior uses the GRU output at the segment's last valid step.
    """

    def __init__(self, state_dim: int, action_dim: int, latent_dim: int, hidden_dim: int, num_layers: int,
                 min_std: float):
        super().__init__()
        self.gru = nn.GRU(state_dim + action_dim, hidden_dim, num_layers=num_layers, batch_first=True)
        self.head = nn.Linear(hidden_dim, 2 * latent_dim)
        self.min_std = min_std

    def forward(self, states: Tensor, actions: Tensor, action_is_pad: Tensor | None = None) -> Independent:
        """states (N, H, S), actions (N, H, A), action_is_pad (N, H) -> Gaussian over z (N, Dz)."""
        out, _ = self.gru(torch.cat([states, actions], dim=-1))
        if action_is_pad is None:
            last = out[:, -1]
        else:
            n_valid = (~action_is_pad).sum(dim=1).clamp(min=1)
            last = out[torch.arange(out.shape[0], device=out.device), n_valid - 1]
        return gaussian_head(self.head(last), self.min_std)


class StatePrior(nn.Module):
    """p_omega(z | s): a state-conditional diagonal Gaussian."""

    def __init__(self, state_dim: int, latent_dim: int, hidden_dim: int, num_layers: int, min_std: float):
        super().__init__()
        self.net = mlp(state_dim, [hidden_dim] * num_layers, 2 * latent_dim)
        self.min_std = min_std

    def forward(self, state: Tensor) -> Independent:
        return gaussian_head(self.net(state), self.min_std)


def timestep_embedding(k: Tensor, dim: int, max_period: float = 10_000.0) -> Tensor:
    """Sinusoidal embedding of diffusion steps k (N,) -> (N, dim)."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, device=k.device, dtype=torch.float32) / half)
    args = k.float()[:, None] * freqs[None]
    return torch.cat([torch.sin(args), torch.cos(args)], dim=-1)


class FiLMBlock(nn.Module):
    """Residual block h + W2 mish(gamma(c) * W1 LN(h) + beta(c)), Eq. 4."""

    def __init__(self, hidden_dim: int, cond_dim: int):
        super().__init__()
        self.norm = nn.LayerNorm(hidden_dim)
        self.fc1 = nn.Linear(hidden_dim, hidden_dim)
        self.film = nn.Linear(cond_dim, 2 * hidden_dim)
        self.fc2 = nn.Linear(hidden_dim, hidden_dim)
        self.act = Mish()
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, h: Tensor, film: Tensor) -> Tensor:
        """h (..., hidden), film = ``self.film(cond)`` (..., 2 hidden), broadcastable to h's leading dims."""
        gamma, beta = film.chunk(2, dim=-1)
        x = (1.0 + gamma) * self.fc1(self.norm(h)) + beta
        return h + self.fc2(self.act(x))


class FiLMDenoiser(nn.Module):
    """eps_theta(a_k, k, s, z) for a flattened chunk of H actions.

    The FiLM conditioning is an MLP of [emb(k), s * keep, keep, z], where ``keep`` is 0 for samples whose
    state was dropped (state dropout, Sec. 3.3) so the network can tell a dropped state from a zero one.
    """

    def __init__(self, horizon: int, action_dim: int, state_dim: int, latent_dim: int, hidden_dim: int,
                 num_blocks: int, cond_dim: int):
        super().__init__()
        self.horizon, self.action_dim = horizon, action_dim
        self.k_dim = cond_dim // 2
        self.cond = mlp(self.k_dim + state_dim + 1 + latent_dim, [cond_dim], cond_dim)
        self.inp = nn.Linear(horizon * action_dim, hidden_dim)
        self.blocks = nn.ModuleList(FiLMBlock(hidden_dim, cond_dim) for _ in range(num_blocks))
        self.out = nn.Sequential(nn.LayerNorm(hidden_dim), nn.Linear(hidden_dim, horizon * action_dim))

    def forward(self, noisy_actions: Tensor, k: Tensor, state: Tensor, z: Tensor, keep_state: Tensor) -> Tensor:
        """noisy_actions (N, H, A), k (N,), state (N, S), z (N, Dz), keep_state (N, 1) -> eps (N, H, A)."""
        return self.denoise(noisy_actions, self.film_params(k, state, z, keep_state))

    def film_params(self, k: Tensor, state: Tensor, z: Tensor, keep_state: Tensor) -> list[Tensor]:
        """Each block's FiLM parameters [gamma, beta] (..., 2 hidden) for inputs with leading dims (...)."""
        c = self.cond(torch.cat([timestep_embedding(k, self.k_dim), state * keep_state, keep_state, z], dim=-1))
        return [block.film(c) for block in self.blocks]

    def denoise(self, noisy_actions: Tensor, film: list[Tensor]) -> Tensor:
        """eps for noisy chunks (..., H, A) under FiLM parameters that broadcast to their leading dims (...)."""
        h = self.inp(noisy_actions.flatten(-2))
        for block, f in zip(self.blocks, film, strict=True):
            h = block(h, f)
        return self.out(h).unflatten(-1, (self.horizon, self.action_dim))


class CDAE(nn.Module):
    """Posterior, prior and diffusion decoder, with the noise schedule of a ``diffusers`` DDIMScheduler."""

    def __init__(self, config, state_dim: int, action_dim: int):
        super().__init__()
        from diffusers.schedulers.scheduling_ddim import DDIMScheduler

        self.config = config
        self.posterior = GRUPosterior(state_dim, action_dim, config.latent_dim, config.encoder_hidden_dim,
                                      config.encoder_layers, config.latent_min_std)
        self.prior = StatePrior(state_dim, config.latent_dim, config.prior_hidden_dim, config.prior_layers,
                                config.latent_min_std)
        self.denoiser = FiLMDenoiser(config.horizon, action_dim, state_dim, config.latent_dim,
                                     config.decoder_hidden_dim, config.decoder_blocks, config.film_embed_dim)
        self.scheduler = DDIMScheduler(
            num_train_timesteps=config.num_train_timesteps,
            beta_schedule=config.beta_schedule,
            clip_sample=True,
            clip_sample_range=1.0,
            set_alpha_to_one=True,
            prediction_type="epsilon",
            timestep_spacing="trailing",  # with fewer DDIM than training steps, still start at step K - 1
        )
        # The M = decode_starts fixed starting points x_K of every decode (see :meth:`decode`); a buffer, so
        # it is checkpointed.
        self.register_buffer("decode_noise", fixed_starts(config.decode_starts, config.horizon, action_dim))
        # (num_inference_steps, device) -> DDIM steps and scalars, see _ddim_schedule
        self._ddim_cache: tuple = (None, None, None)

    def _load_from_state_dict(self, state_dict, prefix, *args, **kwargs):
        key = prefix + "decode_noise"
        if key in state_dict:
            saved = state_dict[key]
            if saved.dim() == 2:  # written before ``decode_starts`` existed: one (H, A) start
                saved = saved.unsqueeze(0)
            if saved.shape[0] != self.decode_noise.shape[0] and saved.shape[1:] == self.decode_noise.shape[1:]:
                # the config asks for another number of starts (e.g. ``lerobot-eval --policy.decode_starts=8``):
                # the starts are fixed draws, not learnt, so take the config's
                saved = fixed_starts(self.decode_noise.shape[0], *saved.shape[1:])
            state_dict[key] = saved
        super()._load_from_state_dict(state_dict, prefix, *args, **kwargs)

    # ---- training-time pieces ----------------------------------------------------------------
    def keep_state_mask(self, n: int, device: torch.device, p_drop: float) -> Tensor:
        """(N, 1) mask, 0 with probability ``p_drop`` (state dropout), else 1."""
        if p_drop <= 0.0:
            return torch.ones(n, 1, device=device)
        return (torch.rand(n, 1, device=device) >= p_drop).float()

    def _schedule_on(self, device: torch.device) -> None:
        """Keep the scheduler's abar table (a plain tensor, not a module buffer) on the policy's device."""
        if self.scheduler.alphas_cumprod.device != device:
            self.scheduler.alphas_cumprod = self.scheduler.alphas_cumprod.to(device)

    def add_noise(self, actions: Tensor, noise: Tensor, k: Tensor) -> Tensor:
        self._schedule_on(actions.device)
        return self.scheduler.add_noise(actions, noise, k)

    def predict_clean(self, noisy: Tensor, eps: Tensor, k: Tensor) -> Tensor:
        """One-step estimate a_0 = (a_k - sqrt(1 - abar_k) eps) / sqrt(abar_k)."""
        self._schedule_on(noisy.device)
        abar = self.scheduler.alphas_cumprod[k].view(-1, 1, 1)
        return (noisy - (1.0 - abar).sqrt() * eps) / abar.sqrt()

    # ---- acting ------------------------------------------------------------------------------
    @torch.no_grad()
    def decode(self, state: Tensor, z: Tensor, starts: Tensor | None = None) -> Tensor:
        """Deterministic DDIM (eta = 0) decode of a chunk: the mean of the chains run from M fixed starts.

        A fixed start makes the latent -> action map f_s(z) a function, as the paper's planning assumes
        (Sec. 3.2): the same (s, z) always decodes to the same actions. The starts ``decode_noise`` (M, H, A)
        are draws of N(0, I), not its mean: an all-zero x_K is far from every input the denoiser saw at step
        K (typical draws have norm sqrt(H * A)) and decodes poorly. Where (s, z) leaves the chunk uncertain,
        one start turns that uncertainty into the same offset in every decoded chunk; the mean over M > 1
        chains approaches the decoder's mean chunk. ``starts`` overrides the buffer (diagnostics).
        ``decode_aggregate="mode"`` takes the mode of the chains around their mean instead (:func:`chains_mode`).
        Returns (N, H, A) in normalised action units.
        """
        chains = self.decode_chains(state, z, starts)
        if self.config.decode_aggregate == "mode":
            return chains_mode(chains)
        return chains.mean(dim=1)

    def decode_chains(self, state: Tensor, z: Tensor, starts: Tensor | None = None) -> Tensor:
        """The M chains of :meth:`decode`, before their mean: (N, M, H, A) in normalised action units."""
        starts = self.decode_noise if starts is None else starts
        n = state.shape[0]
        ks, coefficients = self._ddim_schedule(state.device)
        # The conditioning depends on (k, s, z) only: computed once for all K steps and N samples, in one
        # batch, and broadcast over the M chains of each sample.
        steps = len(ks)
        film = self.denoiser.film_params(ks.repeat_interleave(n), state.repeat(steps, 1), z.repeat(steps, 1),
                                         torch.ones(steps * n, 1, device=state.device))
        film = [f.view(steps, n, 1, -1) for f in film]
        x = starts.expand(n, *starts.shape)  # (N, M, H, A)
        clip = self.scheduler.config.clip_sample_range
        for i, (sqrt_abar, sqrt_1m_abar, sqrt_abar_prev, sqrt_1m_abar_prev) in enumerate(coefficients):
            eps = self.denoiser.denoise(x, [f[i] for f in film])
            x0 = ((x - sqrt_1m_abar * eps) / sqrt_abar).clamp_(-clip, clip)
            x = x0.mul_(sqrt_abar_prev).add_(eps, alpha=sqrt_1m_abar_prev)
        return x

    def _ddim_schedule(self, device: torch.device) -> tuple[Tensor, list[tuple[float, float, float, float]]]:
        """The DDIM steps k of ``scheduler.set_timesteps(num_inference_steps)`` and, per step, the scalars of
        diffusers' ``DDIMScheduler.step`` at eta = 0 (epsilon prediction, x0 clipped to +-clip_sample_range):
        x0 = clip((x - sqrt(1 - abar_k) eps) / sqrt(abar_k)), x_prev = sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps,
        abar_prev taken at k - T / K as diffusers does (its ``final_alpha_cumprod`` below step 0). The same update
        as ``scheduler.step``, with the scalars as Python floats instead of a dozen 0-d tensor ops per step."""
        key = (self.config.num_inference_steps, device)
        if self._ddim_cache[0] != key:
            sch = self.scheduler
            if sch.config.prediction_type != "epsilon" or not sch.config.clip_sample or sch.config.thresholding:
                raise NotImplementedError("decode implements DDIM for epsilon prediction with clip_sample only")
            sch.set_timesteps(self.config.num_inference_steps)
            abar = sch.alphas_cumprod.cpu()  # float32, as diffusers computes these scalars
            stride = sch.config.num_train_timesteps // sch.num_inference_steps
            coefficients = []
            for k in sch.timesteps.tolist():
                a = abar[k]
                a_prev = abar[k - stride] if k - stride >= 0 else torch.as_tensor(sch.final_alpha_cumprod)
                coefficients.append(tuple(float(v) for v in (a.sqrt(), (1 - a).sqrt(), a_prev.sqrt(),
                                                              (1 - a_prev).sqrt())))
            self._ddim_cache = (key, sch.timesteps.to(device), coefficients)
        return self._ddim_cache[1], self._ddim_cache[2]


# ---------------------------------------------------------------------------------------------
# Losses
# ---------------------------------------------------------------------------------------------
def diffusion_loss(eps_pred: Tensor, eps: Tensor, action_is_pad: Tensor | None) -> Tensor:
    """Eq. 5: E ||eps - eps_theta(a_k, k, s, z)||^2, over non-padded actions only."""
    err = F.mse_loss(eps_pred, eps, reduction="none").mean(dim=-1)  # (N, H)
    if action_is_pad is None:
        return err.mean()
    valid = (~action_is_pad).float()
    return (err * valid).sum() / valid.sum().clamp(min=1.0)


def zforce_loss(cdae: CDAE, clean: Tensor, state: Tensor, z: Tensor, keep_state: Tensor, eps_floor: float,
                max_norm: float | None = None, action_is_pad: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Eq. 6: -log(||d pi_low / d z|| + eps), the Z-force barrier against a decoder that ignores z.

    pi_low is the decoder's one-step action prediction a_0(a_k, k, s, z) at the middle diffusion step
    (the authors' code does the same); z is a detached copy, so the barrier trains the decoder, not the
    encoder. The Jacobian norm uses one backward pass on a random projection: for v ~ N(0, I),
    E ||J^T v||^2 = ||J||_F^2, so ||J^T v|| estimates the Frobenius norm without H*A backward passes.

    ``action_is_pad`` (N, H) masks the steps past the episode end out of the projection, so the barrier asks for
    sensitivity only where the diffusion loss trains the decoder (padded steps repeat the last action).

    ``max_norm`` optionally caps the norm inside the log (the authors' code clamps it), so the barrier stops
    pushing once the decoder is that sensitive; ``None`` is Eq. 6 as written, whose gradient 1 / (g + eps)
    only fades as g grows.

    Returns the loss (mean over samples) and the mean estimated Jacobian norm (for logging).
    """
    n = clean.shape[0]
    k = torch.full((n,), cdae.config.num_train_timesteps // 2, device=clean.device, dtype=torch.long)
    z = z.detach().requires_grad_(True)
    noisy = cdae.add_noise(clean, torch.randn_like(clean), k)
    a0 = cdae.predict_clean(noisy, cdae.denoiser(noisy, k, state, z, keep_state), k)
    v = torch.randn_like(a0)
    if action_is_pad is not None:
        v = v * (~action_is_pad).unsqueeze(-1).to(v.dtype)
    (jac_t_v,) = torch.autograd.grad((a0 * v).sum(), z, create_graph=True)
    jac_norm = jac_t_v.norm(dim=-1)
    barrier_norm = jac_norm if max_norm is None else jac_norm.clamp(max=max_norm)
    return -torch.log(barrier_norm + eps_floor).mean(), jac_norm.detach().mean()


def kl_loss(posterior: Independent, prior: Independent) -> Tensor:
    """KL(q_phi(z|tau) || p_omega(z|s)) of Eq. 7, summed over latent dims, averaged over samples."""
    return kl_divergence(posterior, prior).mean()
