"""Traced acting (``GralpConfig.traced_acting``, :mod:`lerobot_gralp.traced`) acts exactly as eager acting.

Each test compares a traced policy with the same policy acting eagerly, bit for bit, over whole rollouts of
``select_action`` (so the posterior of the executed chunk, the planner, CEM and the decode all run traced).
"""

from __future__ import annotations

import copy
import logging

import pytest
import torch
from test_policy import obs, small_config, train_steps

from lerobot_gralp.modeling_gralp import GralpPolicy
from lerobot_gralp.nn_utils import Mish


def trained(**overrides) -> GralpPolicy:
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(stage1_steps=3, stage2_steps=3, **overrides))
    train_steps(policy, 6)  # both stages: FiLM, critic and planner all away from their initial values
    return policy.eval()


def rollout(policy: GralpPolicy, traced: bool, b: int = 2, calls: int = 13, seed: int = 1) -> torch.Tensor:
    """Actions of ``calls`` select_action calls from a reset; the traces made so far are kept."""
    policy.config.traced_acting = traced  # read at every call; set_acting would also drop the traces
    policy.reset()
    torch.manual_seed(seed)  # CEM's draws
    return torch.stack([policy.select_action(obs(b=b, seed=t)) for t in range(calls)])


@pytest.mark.parametrize("overrides", [{}, {"decode_starts": 3}, {"decode_starts": 5, "decode_aggregate": "mode"},
                                       {"use_rtg": True}, {"use_cem": False}, "mish", {"planner_components": 3}],
                         ids=["defaults", "decode_starts=3", "decode_mode", "use_rtg", "no_cem", "one-exp-mish",
                              "mixture"])
def test_traced_acting_gives_the_eager_actions(overrides, monkeypatch):
    if overrides == "mish":  # these tiny models never reach Mish's one-exponential size: make them
        monkeypatch.setattr(Mish, "MIN_NUMEL", 0)
        overrides = {}
    policy = trained(**overrides)
    eager = rollout(policy, traced=False)
    assert torch.equal(rollout(policy, traced=True), eager)
    assert torch.equal(rollout(policy, traced=True), eager)  # the same traces again, after TorchScript optimized
    # them on their second run
    assert torch.equal(rollout(policy, traced=True, b=1), rollout(policy, traced=False, b=1))  # another batch size
    assert torch.equal(rollout(policy, traced=True), eager)  # and back


def test_traces_follow_new_weights_and_acting_settings():
    policy = trained()
    rollout(policy, traced=True)  # traces made
    with torch.no_grad():
        for p in policy.parameters():
            p.mul_(0.9)  # weights change in place, the traces are kept
    assert torch.equal(rollout(policy, traced=True), rollout(policy, traced=False))
    policy.config.cem_population = 5  # a setting a trace holds fixed, changed without set_acting
    assert torch.equal(rollout(policy, traced=True), rollout(policy, traced=False))
    policy.set_acting(decode_starts=5, traced_acting=True)  # five chains, whose mode is not their mean
    mean = rollout(policy, traced=True)  # the decode traced with the mean
    policy.config.decode_aggregate = "mode"  # held fixed by the decode's trace, changed without set_acting
    mode = rollout(policy, traced=False)
    assert not torch.equal(mode, mean)
    assert torch.equal(rollout(policy, traced=True), mode)
    policy.config.decode_aggregate = "mean"
    policy.set_acting(decode_starts=2, traced_acting=True)  # new DDIM starts: a tensor the decode's trace held
    torch.manual_seed(1)
    traced = torch.stack([policy.select_action(obs(b=2, seed=t)) for t in range(9)])
    policy.set_acting(traced_acting=False)
    torch.manual_seed(1)
    eager = torch.stack([policy.select_action(obs(b=2, seed=t)) for t in range(9)])
    assert torch.equal(traced, eager)


def test_a_copied_policy_makes_its_own_traces():
    policy = trained()
    expected = rollout(policy, traced=True)
    copied = copy.deepcopy(policy)  # after tracing: the copy must not reuse the original's traces
    with torch.no_grad():
        for p in copied.parameters():
            p.mul_(0.5)  # the copy's weights, not the original's, must drive the copy's traces
    assert torch.equal(rollout(copied, traced=True), rollout(copied, traced=False))
    assert torch.equal(rollout(policy, traced=True), expected)


def test_an_untraceable_module_acts_eagerly_with_a_warning(monkeypatch, caplog):
    policy = trained()
    eager = rollout(policy, traced=False)

    def refuse(*args, **kwargs):
        raise RuntimeError("no tracing here")

    monkeypatch.setattr(torch.jit, "trace", refuse)
    with caplog.at_level(logging.WARNING, logger="lerobot_gralp.traced"):
        assert torch.equal(rollout(policy, traced=True), eager)
    warnings = [r.getMessage() for r in caplog.records if "could not trace" in r.getMessage()]
    assert len(warnings) == 4 and all("no tracing here" in w for w in warnings)  # once per module
