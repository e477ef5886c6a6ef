"""Unit tests of GralpConfig and GralpPolicy on in-memory batches (fast, CPU)."""

from __future__ import annotations

import re

import pytest
import torch
from lerobot.configs.types import FeatureType, PolicyFeature
from synthetic import optimize

from lerobot_gralp.cdae import chains_bandwidth, chains_mode, fixed_starts, zforce_loss
from lerobot_gralp.cem import cem_refine
from lerobot_gralp.configuration_gralp import GralpConfig
from lerobot_gralp.critics import h_step_target
from lerobot_gralp.modeling_gralp import GralpPolicy

S, E, A = 5, 3, 2


def small_config(**overrides) -> GralpConfig:
    kwargs = dict(
        device="cpu",
        input_features={
            "observation.state": PolicyFeature(FeatureType.STATE, (S,)),
            "observation.environment_state": PolicyFeature(FeatureType.ENV, (E,)),
        },
        output_features={"action": PolicyFeature(FeatureType.ACTION, (A,))},
        horizon=4, latent_dim=4, encoder_hidden_dim=32, prior_hidden_dim=32, decoder_hidden_dim=64,
        film_embed_dim=32, critic_hidden_dim=32, planner_layers=2, planner_heads=2, planner_dim=32,
        planner_context=3, num_train_timesteps=20, num_inference_steps=4, cem_population=16,
        stage1_steps=2, stage2_steps=2, episode_end="terminal", decode_starts=1,
    )
    kwargs.update(overrides)
    kwargs.setdefault("n_action_steps", kwargs["horizon"])  # whole chunks unless a test asks for fewer
    return GralpConfig(**kwargs)


def make_batch(cfg: GralpConfig, b: int = 6, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    w = cfg.planner_context * cfg.horizon + 1
    pad = torch.zeros(b, w, dtype=torch.bool)
    pad[0, : cfg.horizon + 1] = True  # starts near the episode start: first segment(s) padded
    pad[1, -2:] = True  # the episode ends inside the current segment
    return {
        "observation.state": torch.randn(b, w, S, generator=g),
        "observation.environment_state": torch.randn(b, w, E, generator=g),
        "observation.state_is_pad": pad,
        "observation.environment_state_is_pad": pad,
        "action": torch.rand(b, w - 1, A, generator=g) * 2 - 1,
        "action_is_pad": pad[:, :-1],
        "next.reward": torch.rand(b, w - 1, generator=g),
        "next.reward_is_pad": pad[:, :-1],
        "episode_index": torch.zeros(b, dtype=torch.long),
    }


def obs(b: int = 2, seed: int = 0) -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(seed)
    return {"observation.state": torch.randn(b, S, generator=g),
            "observation.environment_state": torch.randn(b, E, generator=g)}


def train_steps(policy: GralpPolicy, n: int, seed: int = 0) -> list[dict]:
    return optimize(policy, (make_batch(policy.config, seed=seed + i) for i in range(n)))


# ---- config ------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("field", "value", "message"),
    [
        ("horizon", 0, "horizon must be an integer >= 1"),
        ("expectile", 1.0, "expectile must be in (0, 1)"),
        ("state_dropout", 1.5, "state_dropout must be in [0, 1)"),
        ("planner_dim", 31, "planner_dim must be divisible by planner_heads"),
        ("num_inference_steps", 50, "num_inference_steps must be <= num_train_timesteps"),
        ("decode_starts", 0, "decode_starts must be an integer >= 1"),
        ("episode_end", "sometimes", "episode_end must be one of"),
        ("cem_elite_fraction", 0.0, "cem_elite_fraction must be in (0, 1]"),
        ("awr_temperature", 0.0, "awr_temperature must be > 0"),
        ("beta_schedule", "cubic", "beta_schedule must be one of"),
        ("critic_layers", 1, "critic_layers must be an integer >= 2"),
        ("cql_estimator", "max", "cql_estimator must be one of"),
        ("cql_proposal_sources", ("prior", "prior"), "cql_proposal_sources must be a non-empty subset of"),
        ("cql_proposal_sources", (), "cql_proposal_sources must be a non-empty subset of"),
        ("cql_proposal_sources", ("prior", "bogus"), "cql_proposal_sources must be a non-empty subset of"),
        ("cql_support_width", 0.0, "cql_support_width must be None or > 0"),
        ("cql_support_state_width", -1.0, "cql_support_state_width must be > 0"),
        ("planner_components", 0, "planner_components must be an integer >= 1"),
        ("planner_min_component_weight", 1.0, "planner_min_component_weight must be in [0, 1)"),
    ],
)
def test_config_validation_names_field_and_range(field, value, message):
    with pytest.raises(ValueError, match=re.escape(f"GralpConfig.{message}")):
        small_config(**{field: value})


def test_support_closeness_is_refused_with_the_mean():
    with pytest.raises(ValueError, match=re.escape("GralpConfig.cql_support_width must be None with "
                                                   "cql_estimator='mean' (the support test leaves proposals out")):
        small_config(cql_support_width=0.1, cql_estimator="mean")
    for estimator in ("hinge", "hinge_value", "logsumexp", "logsumexp_detached"):
        assert small_config(cql_support_width=0.1, cql_estimator=estimator).cql_support_width == 0.1


def test_config_delta_indices_cover_context_segment_and_successor():
    cfg = small_config(horizon=4, planner_context=3)
    assert cfg.observation_delta_indices == list(range(-8, 5))
    assert cfg.action_delta_indices == list(range(-8, 4))
    assert cfg.reward_delta_indices == list(range(-8, 4))


@pytest.mark.parametrize(
    ("inputs", "message"),
    [
        ({"observation.environment_state": PolicyFeature(FeatureType.ENV, (E,))}, "needs 'observation.state'"),
        ({"observation.state": PolicyFeature(FeatureType.STATE, (S,)),
          "observation.images.agentview": PolicyFeature(FeatureType.VISUAL, (84, 84))},
         r"image feature 'observation.images.agentview' must have shape \(C, H, W\); got \(84, 84\)"),
        ({"observation.state": PolicyFeature(FeatureType.STATE, (S, 2))}, "flat vector"),
    ],
)
def test_unusable_feature_sets_are_refused(inputs, message):
    cfg = small_config(input_features=inputs)
    with pytest.raises(ValueError, match=message):
        GralpPolicy(cfg)


def test_image_features_can_be_dropped_explicitly():
    cfg = small_config(ignore_image_features=True, input_features={
        "observation.state": PolicyFeature(FeatureType.STATE, (S,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (E,)),
        "observation.images.agentview": PolicyFeature(FeatureType.VISUAL, (3, 84, 84)),
    })
    assert GralpPolicy(cfg).state_dim == S + E


# ---- training ----------------------------------------------------------------------------------
def test_forward_backward_both_stages_and_stage_switch():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(stage1_steps=2))
    infos = train_steps(policy, 4)
    assert [i["stage"] for i in infos] == [1, 1, 2, 2]
    assert "diffusion_loss" in infos[0] and "zforce_loss" in infos[0]
    assert {"value_loss", "td_loss", "cql_gap", "planner_loss", "proposal_loss"} <= set(infos[2])
    assert int(policy.train_step) == 4
    for info in infos:
        assert all(torch.isfinite(torch.tensor(v)) for v in info.values())


def test_stage1_trains_only_the_cdae_and_stage2_freezes_it():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(stage1_steps=1))
    policy.train()
    loss, _ = policy.forward(make_batch(policy.config))
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.cdae.parameters())
    assert all(p.grad is None for p in policy.critic.parameters())
    assert all(p.grad is None for p in policy.planner.parameters())
    policy.zero_grad(set_to_none=True)
    loss, info = policy.forward(make_batch(policy.config))
    assert info["stage"] == 2
    loss.backward()
    assert all(p.grad is None for p in policy.cdae.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.critic.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.planner.parameters())
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in policy.proposal.parameters())


def test_polyak_update_moves_target_only_in_stage2():
    torch.manual_seed(0)
    cfg = small_config(stage1_steps=1, target_update_tau=0.1)
    policy = GralpPolicy(cfg)
    before = [p.clone() for p in policy.critic_target.parameters()]
    train_steps(policy, 1)  # stage 1: target untouched
    assert all(torch.equal(a, b) for a, b in zip(before, policy.critic_target.parameters(), strict=True))
    online_before = [p.clone() for p in policy.critic.parameters()]
    opt = torch.optim.Adam(policy.get_optim_params())
    loss, _ = policy.forward(make_batch(cfg))
    loss.backward()
    opt.step()
    target_before = [p.clone() for p in policy.critic_target.parameters()]
    policy.update()
    for t_new, t_old, online in zip(policy.critic_target.parameters(), target_before, policy.critic.parameters(),
                                    strict=True):
        torch.testing.assert_close(t_new, 0.9 * t_old + 0.1 * online)
    assert any(not torch.equal(a, b) for a, b in zip(online_before, policy.critic.parameters(), strict=True))


def test_zforce_has_gradient_wrt_decoder_and_ablation_switches_it_off():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config())
    # Break the zero-initialised FiLM layers so z reaches the output.
    train_steps(policy, 1)
    cdae = policy.cdae
    n, h = 8, policy.config.horizon
    actions = torch.rand(n, h, A) * 2 - 1
    state, z = torch.randn(n, S + E), torch.randn(n, policy.config.latent_dim)
    cdae.zero_grad(set_to_none=True)
    loss, jac_norm = zforce_loss(cdae, actions, state, z, torch.ones(n, 1), 1e-3)
    loss.backward()
    grads = [p.grad.abs().sum() for p in cdae.denoiser.parameters() if p.grad is not None]
    assert grads and sum(grads) > 0 and jac_norm > 0
    assert all(p.grad is None for p in cdae.posterior.parameters())  # z is detached

    ablated = GralpPolicy(small_config(use_zforce=False))
    ablated.train()
    _, info = ablated.forward(make_batch(ablated.config))
    assert "zforce_loss" not in info and info["stage1_loss"] == pytest.approx(
        info["diffusion_loss"] + ablated.config.beta_kl * info["kl"], rel=1e-5)


def test_episode_end_masks_for_terminal_and_timeout():
    torch.manual_seed(0)
    batch = make_batch(small_config())
    for episode_end, expect_terminal in (("terminal", True), ("timeout", False)):
        policy = GralpPolicy(small_config(episode_end=episode_end))
        terminal, timeout = policy._episode_ends(policy._window(batch), batch)
        # sample 1's episode ends inside the current segment; no other segment ends
        assert bool(terminal[1, -1]) is expect_terminal and bool(timeout[1, -1]) is not expect_terminal
        for mask in (terminal, timeout):
            assert not mask[0].any() and not mask[:, :-1].any() and not mask[2:].any()
    auto = GralpPolicy(small_config(episode_end="auto"))
    with pytest.raises(ValueError, match="needs the dataset metadata"):
        auto._episode_ends(auto._window(batch), batch)


def test_h_step_target_at_episode_ends():
    g, v = 0.9, torch.tensor([10.0, 10.0, 10.0, 10.0])
    rewards = torch.tensor([[1.0, 2.0, 3.0]] * 4)
    pad = torch.tensor([[False, False, False], [False, False, True], [False, False, True], [False, True, True]])
    terminal = torch.tensor([False, True, False, False])
    timeout = torch.tensor([False, False, True, True])
    y, weight = h_step_target(rewards, pad, v, terminal, timeout, g)
    expected = torch.tensor([
        1 + g * 2 + g**2 * 3 + g**3 * 10,  # no end: H rewards + gamma^H V(s_{t+H})
        1 + g * 2,  # terminal after 2 steps: no bootstrap
        1 + g * 10,  # time-out after 2 steps: 1 reward + gamma V(last recorded state)
        10.0,  # time-out on the first frame: y = V(s_t), no information
    ])
    torch.testing.assert_close(y, expected)
    torch.testing.assert_close(weight, torch.tensor([1.0, 1.0, 1.0, 0.0]))


def test_training_noise_is_a_function_of_seed_step_and_rank(monkeypatch):
    """The step's stream is seeded by (rng_seed, train_step) alone in one process, and every rank of a
    multi-process run draws its own: rank 1's draws differ from rank 0's, rank 0's are the single-process ones."""
    import lerobot_gralp.modeling_gralp as modeling

    policy = GralpPolicy(small_config())
    policy.train_step.fill_(5)
    assert modeling._process_rank() == 0  # no process group here

    def draws(rank: int) -> torch.Tensor:
        # as inside a torch.distributed process group (accelerate's DDP) of which this process is `rank`
        monkeypatch.setattr(torch.distributed, "is_available", lambda: True)
        monkeypatch.setattr(torch.distributed, "is_initialized", lambda: True)
        monkeypatch.setattr(torch.distributed, "get_rank", lambda group=None: rank)
        assert modeling._process_rank() == rank
        with policy._step_rng():
            return torch.randn(4)

    torch.manual_seed(int(policy.rng_seed) * 1_000_003 + 5)
    expected = torch.randn(4)
    torch.manual_seed(123)
    before = torch.randn(3)
    torch.manual_seed(123)
    assert torch.equal(draws(0), expected)
    assert torch.equal(torch.randn(3), before)  # the global stream is left as it was
    assert not torch.allclose(draws(1), expected)
    assert not torch.equal(draws(1), draws(2))


def test_stage1_forward_under_no_grad_skips_zforce():
    policy = GralpPolicy(small_config()).eval()
    with torch.no_grad():
        loss, info = policy.forward(make_batch(policy.config))
    assert torch.isfinite(loss) and "zforce_loss" not in info and info["stage"] == 1


def test_per_sample_reduction_is_refused():
    policy = GralpPolicy(small_config())
    with pytest.raises(ValueError, match="no per-sample"):
        policy.forward(make_batch(policy.config), reduction="none")


def test_dataset_without_rewards_is_refused_for_stage2():
    from types import SimpleNamespace

    meta = SimpleNamespace(repo_id="local/noreward", features={"observation.state": {}, "action": {}})
    with pytest.raises(ValueError, match="no 'next.reward' feature"):
        GralpPolicy(small_config(), dataset_meta=meta)


@pytest.mark.parametrize("key", ["observation.state_is_pad", "action_is_pad", "next.reward_is_pad"])
def test_training_batch_without_padding_masks_is_refused(key):
    """Without the masks every segment would look valid and no episode would ever end."""
    policy = GralpPolicy(small_config(stage1_steps=0))
    batch = make_batch(policy.config)
    del batch[key]
    with pytest.raises(KeyError, match=re.escape(f"needs '{key}'")):
        policy.forward(batch)


def test_dataset_without_done_needs_an_explicit_episode_end():
    from types import SimpleNamespace

    meta = SimpleNamespace(repo_id="local/nodone", total_episodes=2,
                           features={"observation.state": {}, "action": {}, "next.reward": {}})
    with pytest.raises(ValueError, match=r"has no 'next.done'.*--policy.episode_end=terminal"):
        GralpPolicy(small_config(episode_end="auto"), dataset_meta=meta)
    for explicit in ("terminal", "timeout"):
        GralpPolicy(small_config(episode_end=explicit), dataset_meta=meta)
    GralpPolicy(small_config(episode_end="auto", stage2_steps=0), dataset_meta=meta)  # the CDAE alone is fine


def test_acting_before_stage2_trained_warns_once(caplog):
    policy = GralpPolicy(small_config(stage1_steps=2)).eval()
    with caplog.at_level("WARNING", logger="lerobot_gralp.modeling_gralp"):
        for t in range(2 * policy.config.horizon):
            policy.select_action(obs(b=2, seed=t))
    assert sum("UNTRAINED CRITIC AND PLANNER" in r.message for r in caplog.records) == 1
    caplog.clear()
    trained = GralpPolicy(small_config(stage1_steps=2))
    train_steps(trained, 3)
    trained.eval()
    with caplog.at_level("WARNING", logger="lerobot_gralp.modeling_gralp"):
        trained.select_action(obs(b=2))
    assert not any("UNTRAINED" in r.message for r in caplog.records)


def test_lerobot_train_steps_below_the_two_stages_warn_at_start(caplog):
    """lerobot-train builds the policy's scheduler preset with --steps before the first step."""
    cfg = small_config(stage1_steps=5, stage2_steps=5)
    optimizer = torch.optim.Adam([torch.nn.Parameter(torch.zeros(1))], lr=1e-3)
    with caplog.at_level("WARNING", logger="lerobot_gralp.optim"):
        scheduler = cfg.get_scheduler_preset().build(optimizer, num_training_steps=5)
    assert any("--steps=5 is below" in r.message and "untrained critic" in r.message for r in caplog.records)
    caplog.clear()
    with caplog.at_level("WARNING", logger="lerobot_gralp.optim"):
        cfg.get_scheduler_preset().build(optimizer, num_training_steps=10)
    assert not caplog.records
    for _ in range(3):
        optimizer.step()
        scheduler.step()
    assert optimizer.param_groups[0]["lr"] == 1e-3  # constant rates


def test_each_parameter_group_is_clipped_by_its_own_norm():
    """A huge gradient in one group (the planner's) leaves another group's (the critic's) step as Adam alone
    would take it."""
    cfg = small_config(grad_clip_norm=1.0)
    preset = cfg.get_optimizer_preset()
    assert preset.grad_clip_norm == 0.0 and preset.group_clip_norm == 1.0  # lerobot-train's global clip is off
    small, big = torch.nn.Parameter(torch.zeros(3)), torch.nn.Parameter(torch.zeros(3))
    reference = torch.nn.Parameter(torch.zeros(3))
    opt = preset.build([{"params": [small]}, {"params": [big]}])
    alone = torch.optim.Adam([reference], lr=preset.lr)
    for step in range(3):
        small.grad = torch.tensor([0.1, -0.2, 0.3]) * (step + 1)
        # a global clip would scale `small` by a different factor at each step
        big.grad = torch.tensor([50.0 * 10 ** step, 0.0, 0.0])
        reference.grad = small.grad.clone()
        opt.step()
        alone.step()
        assert big.grad.norm().item() == pytest.approx(1.0)  # clipped to its group's bound
    torch.testing.assert_close(small.detach(), reference.detach())


def test_bad_training_batch_shapes_are_clear_errors():
    policy = GralpPolicy(small_config())
    batch = make_batch(policy.config)
    batch["observation.state"] = batch["observation.state"][:, :-1]
    with pytest.raises(ValueError, match=r"'observation.state' has shape .* expects \(B, 13, 5\)"):
        policy.forward(batch)
    batch = make_batch(policy.config)
    del batch["observation.environment_state"]
    with pytest.raises(KeyError, match="needs 'observation.environment_state'"):
        policy.forward(batch)


# ---- acting ------------------------------------------------------------------------------------
def test_select_action_plans_once_per_chunk_and_reset_clears(monkeypatch):
    torch.manual_seed(0)
    policy = GralpPolicy(small_config()).eval()
    calls = []
    original = policy.predict_action_chunk

    def counting(batch, **kw):
        calls.append(1)
        return original(batch, **kw)

    monkeypatch.setattr(policy, "predict_action_chunk", counting)
    h = policy.config.horizon
    actions = [policy.select_action(obs(b=3)) for _ in range(2 * h + 1)]
    assert len(calls) == 3 and all(a.shape == (3, A) for a in actions)
    assert int((~policy._ctx["pad"]).sum(dim=1)[0]) == 3  # three chunk boundaries in the context
    policy.reset()
    assert policy._ctx is None and not policy._queue
    policy.select_action(obs(b=3))
    assert len(calls) == 4 and int((~policy._ctx["pad"]).sum(dim=1)[0]) == 1


def test_previous_skill_is_the_posterior_of_the_executed_chunk():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config()).eval()
    h = policy.config.horizon
    observations = [obs(b=2, seed=t) for t in range(h + 1)]
    actions = [policy.select_action(o) for o in observations[:h]]
    policy.select_action(observations[h])  # the next boundary: plans with the executed chunk as its skill
    states = torch.stack([torch.cat([o["observation.state"], o["observation.environment_state"]], -1)
                          for o in observations[:h]], dim=1)
    expected = policy.cdae.posterior(states, torch.stack(actions, dim=1)).mean
    torch.testing.assert_close(policy._ctx["prev"][:, -1], expected)
    assert policy._ctx["has_prev"][:, -1].all() and not policy._ctx["has_prev"][:, 0].any()


@pytest.mark.parametrize("n_action_steps", [1, 2])
def test_receding_horizon_executes_the_first_actions_and_keeps_tokens_h_steps_apart(monkeypatch, n_action_steps):
    """With n_action_steps = k < H: a plan every k calls, whose first k actions are the ones executed, and planner
    tokens that are the boundaries t, t-H, t-2H (as the training windows' tokens), each with the posterior of the
    H steps executed before it, none for the oldest token or before H steps of the episode (padding before 0)."""
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(n_action_steps=n_action_steps)).eval()
    h, length, k = policy.config.horizon, policy.config.planner_context, n_action_steps
    chunks, planner_inputs = [], []
    original_chunk, original_act = policy.predict_action_chunk, policy._act

    def recording_chunk(batch, **kw):
        chunks.append(original_chunk(batch, **kw))
        return chunks[-1]

    def recording_act(name, *inputs):
        if name == "planner":
            planner_inputs.append([x.clone() for x in inputs])
        return original_act(name, *inputs)

    monkeypatch.setattr(policy, "predict_action_chunk", recording_chunk)
    monkeypatch.setattr(policy, "_act", recording_act)
    steps = (length + 1) * h + 1  # the last boundaries' oldest token lies H steps into the episode
    observations = [obs(b=2, seed=t) for t in range(steps)]
    actions = [policy.select_action(o) for o in observations]
    assert len(chunks) == len(range(0, steps, k))
    for t, action in enumerate(actions):
        torch.testing.assert_close(action, chunks[t // k][:, t % k], rtol=0, atol=0)
    states = [torch.cat([o["observation.state"], o["observation.environment_state"]], -1) for o in observations]
    for plan, (ctx_states, prev, has_prev, pad) in enumerate(planner_inputs):
        t = plan * k
        assert ctx_states.shape[1] == length
        for j in range(length):
            tau = t - (length - 1 - j) * h
            assert bool(pad[0, j]) == (tau < 0), (t, j)
            if tau < 0:
                continue
            torch.testing.assert_close(ctx_states[:, j], states[tau], rtol=0, atol=0)
            assert bool(has_prev[0, j]) == (j > 0 and tau >= h), (t, j)
            if j > 0 and tau >= h:
                expected = policy.cdae.posterior(torch.stack(states[tau - h:tau], 1),
                                                 torch.stack(actions[tau - h:tau], 1)).mean
                torch.testing.assert_close(prev[:, j], expected)


@pytest.mark.parametrize("value", [0, 3, 5])
def test_n_action_steps_must_divide_the_horizon(value):
    with pytest.raises(ValueError, match=r"n_action_steps must be None or an integer in \[1, horizon=4\] that "):
        small_config(n_action_steps=value)


def test_set_acting_changes_n_action_steps():
    policy = GralpPolicy(small_config()).eval()
    policy.set_acting(n_action_steps=2)
    assert policy._queue.maxlen == 2 and policy.config.action_steps == 2
    policy.select_action(obs(b=2))
    assert len(policy._queue) == 1


@pytest.mark.parametrize(("horizon", "expected"), [(8, 4), (4, 2), (1, 1), (5, 5)])
def test_n_action_steps_none_resolves_to_half_the_chunk(horizon, expected):
    """None (the default) is stored resolved, so a saved config says what the policy executes: H/2 for an even H,
    else H; ``set_acting(n_action_steps=None)`` resolves it the same way."""
    cfg = small_config(horizon=horizon, n_action_steps=None)
    assert cfg.n_action_steps == expected and cfg.action_steps == expected
    policy = GralpPolicy(small_config(n_action_steps=1)).eval()
    policy.set_acting(n_action_steps=None)
    assert policy.config.n_action_steps == 2 and policy._queue.maxlen == 2


def test_defaults_are_the_settings_chosen_on_validation_seeds():
    """docs/RESULTS.md, "Mixed Lift: the uncapped Z-force barrier": the barrier capped at 2, 32 DDIM starts and a
    plan every 4 steps of the 8-step chunk."""
    cfg = GralpConfig()
    assert (cfg.zforce_max_norm, cfg.decode_starts, cfg.horizon, cfg.n_action_steps) == (2.0, 32, 8, 4)


@pytest.mark.parametrize("n_action_steps", [4, 1, 2])
def test_batch_size_change_resets_the_queue(n_action_steps):
    policy = GralpPolicy(small_config(n_action_steps=n_action_steps)).eval()
    for _ in range(policy.config.horizon):  # the change comes at a chunk boundary, with H steps executed
        policy.select_action(obs(b=2))
    assert policy.select_action(obs(b=3)).shape == (3, A)
    assert len(policy._executed) == 1 and not policy._ctx["has_prev"].any()


def test_predict_action_chunk_shape_and_bounds():
    policy = GralpPolicy(small_config()).eval()
    chunk = policy.predict_action_chunk(obs(b=4))
    assert chunk.shape == (4, policy.config.horizon, A)
    assert chunk.abs().max() <= 1.0 + 1e-5  # DDIM samples are clipped to the normalised range


@pytest.mark.parametrize("use_cem", [True, False])
def test_fixed_seed_gives_identical_actions(use_cem):
    """Two instances built separately from the same seed act identically for the same action seed."""
    def build():
        torch.manual_seed(0)
        policy = GralpPolicy(small_config(use_cem=use_cem))
        train_steps(policy, 3)  # FiLM starts at zero: a few steps make the decode depend on z
        return policy.eval()

    def rollout(policy, seed):
        torch.manual_seed(seed)
        policy.reset()
        return torch.stack([policy.select_action(obs(b=2, seed=t)) for t in range(10)])

    first, second = build(), build()
    torch.testing.assert_close(rollout(first, 1), rollout(second, 1), rtol=0, atol=0)
    if use_cem:  # CEM's draws come from the seeded global generator: another seed searches elsewhere
        assert not torch.equal(rollout(first, 1), rollout(second, 2))


def test_decode_is_deterministic():
    """DDIM decoding is a function of (s, z): two separately built instances decode alike, whatever the RNG."""
    def build():
        torch.manual_seed(0)
        return GralpPolicy(small_config()).eval()

    first, second = build(), build()
    s, z = torch.randn(3, S + E), torch.randn(3, first.config.latent_dim)
    torch.manual_seed(1)
    a = first.cdae.decode(s, z)
    torch.manual_seed(2)
    torch.testing.assert_close(a, second.cdae.decode(s, z), rtol=0, atol=0)


def test_decode_starts_averages_the_chains_of_fixed_starts():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(decode_starts=3)).eval()
    cdae = policy.cdae
    assert cdae.decode_noise.shape == (3, policy.config.horizon, A)
    s, z = torch.randn(2, S + E), torch.randn(2, policy.config.latent_dim)
    singles = [cdae.decode(s, z, starts=cdae.decode_noise[i:i + 1]) for i in range(3)]
    torch.testing.assert_close(cdae.decode(s, z), torch.stack(singles).mean(0), rtol=1e-5, atol=1e-6)
    assert (singles[0] - singles[1]).abs().max() > 1e-3  # the starts differ, so averaging does something
    # A single start is the original buffer: the same draw as randn(H, A) with seed 0.
    one = GralpPolicy(small_config()).cdae.decode_noise
    torch.testing.assert_close(one[0], torch.randn(policy.config.horizon, A,
                                                   generator=torch.Generator().manual_seed(0)), rtol=0, atol=0)


def test_chains_mode_picks_the_group_nearest_the_mean_and_keeps_one_cloud_at_its_mean():
    # 1-D chains 10, 0, 0.1 and 0.2 (M = 4, k = ceil(4 / 4) = 1): each chain's squared distance to its nearest
    # other chain is 96.04, 0.01, 0.01, 0.01, so h^2 = their lower middle value 0.01. From the mean 2.575 the first
    # step puts all weight on 0.2 (the next weight is e^-24 of it), and the shift then settles at the mode of the
    # kernel density of the group 0, 0.1, 0.2 (bandwidth 0.1, the group's spacing), 0.1 by symmetry; the outlier
    # 10 is 98 bandwidths away and weighs nothing. The mean, 2.575, lies between the groups, and a shift started
    # from the first chain would stay at 10.
    chains = torch.tensor([10.0, 0.0, 0.1, 0.2]).view(1, 4, 1, 1)
    assert chains_bandwidth(chains.flatten(2)).item() == pytest.approx(0.01)
    assert chains_mode(chains).item() == pytest.approx(0.1, abs=1e-4)
    assert chains.mean().item() == pytest.approx(2.575)
    # Chains placed symmetrically about a point (each x beside 2c - x) are one cloud: its weights are symmetric at
    # every step, so the shift never leaves the mean, which is c.
    half = torch.tensor([[1.0, 2.0], [3.0, -1.0], [-1.0, 5.0], [-3.0, 0.0]])
    c = torch.tensor([0.5, 0.25])
    cloud = torch.cat([half, 2 * c - half]).view(1, 8, 1, 2)
    torch.testing.assert_close(chains_mode(cloud), c.view(1, 1, 2), rtol=0, atol=1e-6)
    # One chain is returned as it is; samples of a batch are independent.
    one = torch.randn(3, 1, 2, 2)
    assert torch.equal(chains_mode(one), one[:, 0])
    both = torch.cat([chains.expand(1, 4, 1, 1), torch.tensor([5.0, 5.0, 5.0, 5.0]).view(1, 4, 1, 1)])
    torch.testing.assert_close(chains_mode(both).flatten(), torch.tensor([0.1, 5.0]), rtol=0, atol=1e-4)


def test_chains_bandwidth_is_the_median_squared_distance_to_the_ceil_m_over_4th_nearest_chain():
    # Six 1-D chains 0, 1, 3, 6, 10, 15 (k = ceil(6 / 4) = 2). Each one's distances to the others, nearest first:
    # 0: 1, 3, ...; 1: 1, 2, ...; 3: 2, 3, ...; 6: 3, 4, ...; 10: 4, 5, ...; 15: 5, 9, ... The 2nd nearest, squared:
    # 9, 4, 9, 16, 25, 81, whose lower middle value is 9 (k = 1 would give 4: 1, 1, 4, 9, 16, 25; k = 3, 25).
    x = torch.tensor([0.0, 1.0, 3.0, 6.0, 10.0, 15.0]).view(1, 6, 1)
    assert chains_bandwidth(x).item() == pytest.approx(9.0)
    # in several dimensions the squared Euclidean distance, per sample: the same chains in two equal dimensions
    # (each squared distance twice as large: 18), and those scaled by 2 (four times that: 72)
    two = torch.cat([x, x], dim=-1)
    torch.testing.assert_close(chains_bandwidth(torch.cat([two, 2 * two])), torch.tensor([18.0, 72.0]),
                               rtol=0, atol=1e-5)


def test_decode_aggregate_mode_decodes_the_mode_of_the_same_chains():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(decode_starts=5)).eval()
    s, z = torch.randn(2, S + E), torch.randn(2, policy.config.latent_dim)
    chains = policy.cdae.decode_chains(s, z)
    torch.testing.assert_close(policy.cdae.decode(s, z), chains.mean(1), rtol=0, atol=0)
    policy.set_acting(decode_aggregate="mode")
    torch.testing.assert_close(policy.cdae.decode(s, z), chains_mode(chains), rtol=0, atol=0)
    assert (chains_mode(chains) - chains.mean(1)).abs().max() > 1e-4  # the two differ on these chains
    with pytest.raises(ValueError, match="decode_aggregate must be one of"):
        policy.set_acting(decode_aggregate="median")


def test_set_acting_changes_acting_only_and_validates():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config()).eval()
    weights = {k: v.clone() for k, v in policy.state_dict().items() if k != "cdae.decode_noise"}
    policy.select_action(obs(b=2))
    policy.set_acting(decode_starts=4, use_cem=False)
    assert not policy.config.use_cem and len(policy._queue) == 0  # queue cleared
    torch.testing.assert_close(policy.cdae.decode_noise,
                               fixed_starts(4, policy.config.horizon, A), rtol=0, atol=0)
    for name, value in weights.items():
        assert torch.equal(policy.state_dict()[name], value), name
    with pytest.raises(ValueError, match=r"\['horizon'\] are not acting-time fields"):
        policy.set_acting(horizon=2)
    with pytest.raises(ValueError, match="cem_elite_fraction"):
        policy.set_acting(cem_elite_fraction=1.5)
    assert policy.config.cem_elite_fraction == small_config().cem_elite_fraction  # a refused value is not kept


def test_bad_observation_shapes_are_clear_errors():
    policy = GralpPolicy(small_config()).eval()
    with pytest.raises(ValueError, match=r"'observation.state' has shape \(2, 7\); GRALP expects \(B, 5\)"):
        policy.select_action({"observation.state": torch.zeros(2, 7),
                              "observation.environment_state": torch.zeros(2, E)})
    with pytest.raises(KeyError, match="needs 'observation.environment_state'"):
        policy.select_action({"observation.state": torch.zeros(2, S)})


def test_cem_improves_on_the_proposal_and_never_returns_worse():
    torch.manual_seed(0)
    target = torch.tensor([[2.0, -1.0], [0.5, 0.5]])

    def score(c):
        return -((c - target.unsqueeze(1)) ** 2).sum(-1)

    mean, std = torch.zeros(2, 2), torch.ones(2, 2)
    best, best_score = cem_refine(score, mean, std, iterations=3, population=64, elite_fraction=0.1, min_std=0.05)
    assert (best_score >= score(mean.unsqueeze(1)).squeeze(1)).all()
    assert ((best - target) ** 2).sum(-1).max() < 0.3


# ---- checkpoints -------------------------------------------------------------------------------
@pytest.mark.parametrize("components", [1, 3])
def test_save_load_round_trip_gives_identical_actions(tmp_path, components):
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(stage1_steps=1, planner_components=components))
    train_steps(policy, 2)
    policy.save_pretrained(tmp_path / "ckpt")
    loaded = GralpPolicy.from_pretrained(tmp_path / "ckpt")
    assert int(loaded.train_step) == 2 and int(loaded.rng_seed) == int(policy.rng_seed)
    for (name, a), (_, b) in zip(policy.state_dict().items(), loaded.state_dict().items(), strict=True):
        assert torch.equal(a, b), name
    policy.eval()

    def act(p):
        torch.manual_seed(3)
        p.reset()
        return torch.stack([p.select_action(obs(b=2, seed=t)) for t in range(6)])

    torch.testing.assert_close(act(policy), act(loaded), rtol=0, atol=0)


def test_checkpoint_with_a_single_2d_decode_start_still_loads():
    """Checkpoints written before ``decode_starts`` stored decode_noise as (H, A)."""
    policy = GralpPolicy(small_config())
    state = policy.state_dict()
    state["cdae.decode_noise"] = state["cdae.decode_noise"][0].clone()
    fresh = GralpPolicy(small_config())
    fresh.load_state_dict(state)
    torch.testing.assert_close(fresh.cdae.decode_noise, policy.cdae.decode_noise, rtol=0, atol=0)


def test_loading_with_another_decode_starts_takes_the_configs_starts(tmp_path):
    """``lerobot-eval --policy.path=CKPT --policy.decode_starts=8`` loads a checkpoint trained with M = 1."""
    from lerobot.configs.policies import PreTrainedConfig

    GralpPolicy(small_config()).save_pretrained(tmp_path / "ckpt")
    config = PreTrainedConfig.from_pretrained(tmp_path / "ckpt")
    config.decode_starts = 8
    loaded = GralpPolicy.from_pretrained(tmp_path / "ckpt", config=config)
    torch.testing.assert_close(loaded.cdae.decode_noise, fixed_starts(8, config.horizon, A), rtol=0, atol=0)


def test_auto_episode_end_reads_done_and_truncated_from_episode_stats(tmp_path):
    import numpy as np
    from lerobot.datasets import LeRobotDataset, LeRobotDatasetMetadata

    feats = {"observation.state": {"dtype": "float32", "shape": (S,), "names": None},
             "action": {"dtype": "float32", "shape": (A,), "names": None},
             "next.reward": {"dtype": "float32", "shape": (1,), "names": None},
             "next.done": {"dtype": "bool", "shape": (1,), "names": None},
             "next.truncated": {"dtype": "bool", "shape": (1,), "names": None}}
    ds = LeRobotDataset.create("local/ends", fps=10, features=feats, root=tmp_path / "ends", use_videos=False)
    # episode 0 terminates; episode 1 times out the way LeRobot's recorders mark it (done and truncated);
    # episode 2 times out with done left False
    for done_last, truncated_last in ((True, False), (True, True), (False, False)):
        for t in range(5):
            last = t == 4
            ds.add_frame({"observation.state": np.zeros(S, np.float32), "action": np.zeros(A, np.float32),
                          "next.reward": np.zeros(1, np.float32), "next.done": np.array([last and done_last]),
                          "next.truncated": np.array([last and truncated_last]), "task": "t"})
        ds.save_episode()
    ds.finalize()
    meta = LeRobotDatasetMetadata("local/ends", root=tmp_path / "ends")
    cfg = small_config(episode_end="auto", input_features={"observation.state": PolicyFeature(FeatureType.STATE, (S,))})
    policy = GralpPolicy(cfg, dataset_meta=meta)
    assert policy._episode_terminal.tolist() == [True, False, False]


def test_diagnostics_report_every_error_and_leave_the_decode_noise_unchanged():
    from lerobot_gralp import diagnostics

    policy = GralpPolicy(small_config())
    train_steps(policy, 3)
    policy.eval()
    noise = policy.cdae.decode_noise.clone()
    batch = make_batch(policy.config, b=8, seed=99)
    errors = diagnostics.reconstruction_errors(policy, batch)
    assert set(errors) == {"action_variance", "mse_posterior", "mse_prior", "mse_shuffled", "offset_posterior",
                           "mse_zero_start"}
    assert all(v > 0 and v == v for v in errors.values())
    assert errors["mse_zero_start"] != errors["mse_posterior"]
    assert errors["offset_posterior"] ** 2 <= errors["mse_posterior"]  # the mean error's square <= the MSE
    torch.testing.assert_close(policy.cdae.decode_noise, noise, rtol=0, atol=0)
    sens = diagnostics.latent_sensitivity(policy, batch, radii=(0.5, 1.0))
    assert set(sens) == {0.5, 1.0} and all(v > 0 for v in sens.values())
