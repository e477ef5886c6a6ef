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

from .nn_utils import gaussian_head, mlp


def fixed_starts(m: int, horizon: int, action_dim: int) -> Tensor:
    """M fixed draws of N(0, I), shape (M, H, A), from torch's CPU generator seeded with 0."""
    return torch.randn(m, horizon, action_dim, generator=torch.Generator().manual_seed(0))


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
        nn.init.zeros_(self.film.weight)
        nn.init.zeros_(self.film.bias)

    def forward(self, h: Tensor, cond: Tensor) -> Tensor:
        gamma, beta = self.film(cond).chunk(2, dim=-1)
        x = (1.0 + gamma) * self.fc1(self.norm(h)) + beta
        return h + self.fc2(F.mish(x))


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
        c = self.cond(torch.cat([timestep_embedding(k, self.k_dim), state * keep_state, keep_state, z], dim=-1))
        h = self.inp(noisy_actions.flatten(1))
        for block in self.blocks:
            h = block(h, c)
        return self.out(h).view(-1, self.horizon, self.action_dim)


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
        Returns (N, H, A) in normalised action units.
        """
        starts = self.decode_noise if starts is None else starts
        n, m = state.shape[0], starts.shape[0]
        x = starts.repeat(n, 1, 1)  # (N * M, H, A): sample i uses rows i*M .. i*M + M - 1
        state, z = state.repeat_interleave(m, dim=0), z.repeat_interleave(m, dim=0)
        keep = torch.ones(n * m, 1, device=state.device)
        self._schedule_on(state.device)
        self.scheduler.set_timesteps(self.config.num_inference_steps, device=state.device)
        for k in self.scheduler.timesteps:
            eps = self.denoiser(x, k.expand(n * m).to(state.device), state, z, keep)
            x = self.scheduler.step(eps, k, x, eta=0.0).prev_sample
        return x.view(n, m, *x.shape[1:]).mean(dim=1)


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
