"""GRALP's training-loop presets for ``lerobot-train``: Adam with a gradient clip per parameter group, and a
constant learning-rate schedule that checks ``--steps`` against the two stages.

``lerobot-train`` clips the global gradient norm over all parameters before the optimizer step. GRALP trains
three groups at once in stage 2 (the frozen CDAE aside: critics, planner + proposal head), and their
gradients differ by two orders of magnitude: the planner's AWR likelihood of sharp Gaussians reaches norms of
100-500 while the critic's TD gradient stays at 1-5 (``scripts/sweep.py`` logs ``grad_norm_*``). One global
clip then scales the critic's gradient by the planner's norm, a factor that shrinks as the planner sharpens,
while Adam's second-moment estimate still remembers the larger gradients of earlier steps: the critic's steps
shrink with it. :class:`GroupClippedAdam` clips each group by its own norm instead, so no group's gradient
sets another's step; the preset turns LeRobot's global clip off (``grad_clip_norm=0``, which LeRobot still
logs as the norm).
"""

from __future__ import annotations

import logging
from dataclasses import dataclass

import torch
from lerobot.optim import AdamConfig
from lerobot.optim.optimizers import OptimizerConfig
from lerobot.optim.schedulers import LRSchedulerConfig
from torch.optim import Optimizer
from torch.optim.lr_scheduler import LambdaLR

logger = logging.getLogger(__name__)


class GroupClippedAdam(torch.optim.Adam):
    """Adam that first clips the gradient norm of each parameter group to ``group_clip_norm`` (0: no clip)."""

    def __init__(self, params, group_clip_norm: float = 10.0, **kwargs):
        super().__init__(params, **kwargs)
        self.group_clip_norm = group_clip_norm

    @torch.no_grad()
    def step(self, closure=None):
        if self.group_clip_norm > 0:
            for group in self.param_groups:
                grads = [p for p in group["params"] if p.grad is not None]
                if grads:
                    torch.nn.utils.clip_grad_norm_(grads, self.group_clip_norm)
        return super().step(closure)


@OptimizerConfig.register_subclass("gralp_adam")
@dataclass
class GralpAdamConfig(AdamConfig):
    """LeRobot's Adam config plus ``group_clip_norm``: the clip applied to each parameter group's gradient.

    ``grad_clip_norm`` is LeRobot's global clip, applied by ``lerobot-train`` before the step; GRALP's preset
    sets it to 0 (off) and clips per group instead.
    """

    group_clip_norm: float = 10.0

    def build(self, params) -> torch.optim.Optimizer:
        return GroupClippedAdam(params, group_clip_norm=self.group_clip_norm, lr=self.lr, betas=self.betas,
                                eps=self.eps, weight_decay=self.weight_decay)


@LRSchedulerConfig.register_subclass("gralp")
@dataclass
class GralpSchedulerConfig(LRSchedulerConfig):
    """Constant learning rates over both stages, and the one place that sees ``lerobot-train --steps``.

    ``lerobot-train`` builds the scheduler with the run's total step count before the first step (as for
    VQ-BeT's two-phase schedule), so this is where a ``--steps`` that does not match the planned stages is
    reported: a run shorter than ``stage1_steps + stage2_steps`` cuts stage 2 short, or never reaches it.
    """

    num_warmup_steps: int | None = None
    stage1_steps: int = 0
    stage2_steps: int = 0

    def build(self, optimizer: Optimizer, num_training_steps: int) -> LambdaLR:
        planned = self.stage1_steps + self.stage2_steps
        if num_training_steps < planned:
            stage2 = max(0, num_training_steps - self.stage1_steps)
            logger.warning(
                "lerobot-train --steps=%d is below GRALP's stage1_steps + stage2_steps = %d: stage 2 (critics and "
                "planner) will train %d of its %d steps%s. Set --steps=%d.",
                num_training_steps, planned, stage2, self.stage2_steps,
                " (none: the policy will act with an untrained critic and planner)" if stage2 == 0 else "", planned,
            )
        return LambdaLR(optimizer, lambda _: 1.0)
