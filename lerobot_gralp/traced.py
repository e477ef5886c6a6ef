"""Acting-time graphs: the modules of a chunk boundary run as TorchScript traces.

At batch 1 a chunk boundary (planner, CEM, DDIM decode) is a few hundred small tensor operations, and on a
CPU most of its time is not their arithmetic but the Python around them: ``nn.Module`` calls,
``nn.TransformerEncoder``'s fast-path checks, argument parsing, for each of about 300 operations. A trace
(``torch.jit.trace``) records the same ATen operations once and replays them from C++: the same
operations on the same tensors, so the same numbers (``tests/test_traced.py``), and a chunk boundary takes
about two thirds of the eager time here (``docs/RESULTS.md``, "Acting speed").

:class:`TracedCalls` makes one trace per module and input signature (shapes, dtypes, devices) on first use,
so a new batch size costs one trace (a fraction of a second). The traced modules are small wrappers that
hold the policy's own submodules, so the traces read the live parameters and buffers: training or loading
weights in place does not make them stale. What a trace does hold fixed is its Python values (the CEM
settings, the number of DDIM steps, how the decode's chains are combined) and tensors assigned anew
(``decode_noise``): those settings are part of each trace's signature, and ``GralpPolicy.set_acting``, which
assigns new starts, drops the traces. Where
tracing fails, the call runs eagerly and a warning says so once.

On a CPU the traces give the eager numbers bit for bit. On a GPU, TorchScript may fuse chains of elementwise
operations, which can round differently in the last bits (not tested here: no GPU).

TorchScript is deprecated in favour of ``torch.compile`` and ``torch.export``, which on this CPU gave no
speed-up at this size (measured: the compiled decode took as long as the eager one, after 35 s of compiling;
an exported one no less than eager). Its deprecation warning is silenced here, for these calls only.
"""

from __future__ import annotations

import logging
import warnings

import torch
from torch import Tensor, nn

from .cem import mixture_cem_refine
from .planner import plan_components

logger = logging.getLogger(__name__)


class TracedCalls:
    """``calls(name, module, *inputs)``: ``module(*inputs)`` through a trace made for this input signature."""

    def __init__(self):
        self._traces: dict[tuple, torch.jit.ScriptModule] = {}
        self._failed: set[str] = set()

    def clear(self) -> None:
        self._traces.clear()

    def __deepcopy__(self, memo) -> TracedCalls:  # traces are a cache: a copied policy makes its own
        return TracedCalls()

    def __getstate__(self) -> dict:
        return {"_traces": {}, "_failed": set(self._failed)}

    def __call__(self, name: str, module: nn.Module, *inputs: Tensor, settings: tuple = ()):
        """``settings``: the Python values the module reads (held fixed by a trace), part of the signature."""
        if name in self._failed:
            return module(*inputs)
        key = (name, settings, torch.is_autocast_enabled(), *((tuple(x.shape), x.dtype, x.device) for x in inputs))
        trace = self._traces.get(key)
        if trace is None:
            accelerators = sorted({x.device for x in inputs if x.device.type != "cpu"}, key=str)
            device_type = accelerators[0].type if accelerators else "cuda"
            try:
                # Tracing runs the module once: its random draws (CEM's) must not advance the generators.
                with warnings.catch_warnings(), torch.random.fork_rng(devices=accelerators, device_type=device_type):
                    warnings.simplefilter("ignore")  # TorchScript's deprecation notice and tracer hints
                    trace = torch.jit.trace(module, inputs, check_trace=False)
            except Exception as err:  # noqa: BLE001  (an untraceable module still acts, eagerly)
                logger.warning("GRALP: could not trace %s for acting (%s: %s); running it eagerly", name,
                               type(err).__name__, err)
                self._failed.add(name)
                return module(*inputs)
            self._traces[key] = trace
        return trace(*inputs)


class PlannerLast(nn.Module):
    """The planner's components at the last context position: weights (B, K), means and stds (B, K, Dz)
    (K = 1 for the Gaussian planner)."""

    def __init__(self, planner: nn.Module):
        super().__init__()
        self.planner = planner

    def forward(self, states: Tensor, prev: Tensor, has_prev: Tensor, pad: Tensor,
                rtg: Tensor | None = None) -> tuple[Tensor, Tensor, Tensor]:
        weights, means, stds = plan_components(self.planner(states, prev, has_prev, pad, rtg=rtg))
        return weights[:, -1], means[:, -1], stds[:, -1]


class CriticCEM(nn.Module):
    """CEM from the planner's components, scored by the critic's min(Q1, Q2): the best latent (B, Dz)."""

    def __init__(self, critic: nn.Module, config):
        super().__init__()
        self.critic = critic
        self.config = config

    def forward(self, state: Tensor, weights: Tensor, means: Tensor, stds: Tensor) -> Tensor:
        c = self.config
        z, _ = mixture_cem_refine(lambda candidates: self.critic.q_min_candidates(state, candidates), weights,
                                  means, stds, c.cem_iterations, c.cem_population, c.cem_elite_fraction,
                                  c.cem_min_std, c.planner_min_component_weight)
        return z


class Decode(nn.Module):
    """The CDAE's deterministic DDIM decode (N, H, A)."""

    def __init__(self, cdae: nn.Module):
        super().__init__()
        self.cdae = cdae

    def forward(self, state: Tensor, z: Tensor) -> Tensor:
        return self.cdae.decode(state, z)


class PosteriorMean(nn.Module):
    """The posterior mean of an executed chunk: states (B, H, S), actions (B, H, A) -> (B, Dz)."""

    def __init__(self, posterior: nn.Module):
        super().__init__()
        self.posterior = posterior

    def forward(self, states: Tensor, actions: Tensor) -> Tensor:
        return self.posterior(states, actions).mean
