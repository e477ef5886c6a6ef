#!/usr/bin/env python
"""Break the method on purpose, one change at a time, and check that the tests notice.

    python scripts/check_mutations.py            # every mutation (about 50 minutes on 2 cores)
    python scripts/check_mutations.py -k awr     # the mutations whose name contains "awr"

For each mutation below, the repository's package and tests are copied to a scratch folder, one exact piece
of code is replaced (the replaced text must occur exactly once), and the tests named for it run there against
the copy (``PYTHONPATH`` puts the copy first). A mutation is *caught* when one of those tests fails; a
mutation whose tests still pass, or that breaks the import or collection instead of a test, is reported as
missed and the script exits with status 1. Before the mutations, the same tests must pass on the unchanged
copy. The list is the one in ``tests/test_method.py``'s docstring, which says which test catches which change.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
METHOD = "tests/test_method.py"
POLICY = "tests/test_policy.py"
ZFORCE_ABLATION = f"{POLICY}::test_zforce_has_gradient_wrt_decoder_and_ablation_switches_it_off"
ACTING_DECODES_THE_CEM_LATENT_OR_THE_PLANNER_MEAN = f"{METHOD}::test_acting_decodes_the_cem_latent_or_the_planner_mean"
AWR_WEIGHTS_ARE_EXP_ADVANTAGE_OVER_TEMPERATURE = f"{METHOD}::test_awr_weights_are_exp_advantage_over_temperature"
CEM_FIRST_ROUND_USES_THE_STD_FLOOR = f"{METHOD}::test_cem_first_round_uses_the_std_floor"
CEM_SCORES = f"{METHOD}::test_cem_scores_each_candidate_by_q_min_of_its_state"
CEM_RETURNS_ITS_BEST_CANDIDATE = f"{METHOD}::test_cem_returns_its_best_candidate"
CONSERVATIVE_GAP_VALUES_AND_GRADIENTS = f"{METHOD}::test_conservative_gap_values_and_gradients"
SOFT_MAXIMUM_FIXED_POINT = f"{METHOD}::test_soft_maximum_cql_ties_the_better_in_support_modes_of_one_state"
SOFT_MAXIMUM_LOCAL_PROPOSALS = f"{METHOD}::test_soft_maximum_cql_keeps_the_modes_apart_when_proposals_stay_local"
MEAN_AND_HINGE_FIXED_POINTS = f"{METHOD}::test_mean_and_hinge_cql_fixed_points_on_one_state"
DECODE_IS_DDIM_OF_THE_DENOISER_GIVEN_S_AND_Z = f"{METHOD}::test_decode_is_ddim_of_the_denoiser_given_s_and_z"
EXPECTILE_LOSS_WEIGHTS_THE_TWO_SIDES = f"{METHOD}::test_expectile_loss_weights_the_two_sides"
H_STEP_TARGET_AT_EPISODE_ENDS = f"{POLICY}::test_h_step_target_at_episode_ends"
HORIZON_ONE = f"{METHOD}::test_horizon_one_plans_every_step_with_one_step_targets"
KL_IS_THE_CLOSED_FORM_GAUSSIAN_KL = f"{METHOD}::test_kl_is_the_closed_form_gaussian_kl"
ONLY_THE_KL_TRAINS_THE_PRIOR = f"{METHOD}::test_only_the_kl_trains_the_prior"
PLANNER_IS_CAUSAL_AND_IGNORES_PADDED_TOKENS = f"{METHOD}::test_planner_is_causal_and_ignores_padded_tokens"
POLYAK_MOVES_THE_TARGET_BY_TAU = f"{METHOD}::test_polyak_moves_the_target_by_tau"
POLYAK_UPDATE_MOVES_TARGET_ONLY_IN_STAGE2 = f"{POLICY}::test_polyak_update_moves_target_only_in_stage2"
PREVIOUS_SKILL = f"{POLICY}::test_previous_skill_is_the_posterior_of_the_executed_chunk"
RECEDING_HORIZON = f"{POLICY}::test_receding_horizon_executes_the_first_actions_and_keeps_tokens_h_steps_apart"
Q_MIN_IS_THE_ELEMENTWISE_MINIMUM = f"{METHOD}::test_q_min_is_the_elementwise_minimum"
RTG_TOKEN = f"{METHOD}::test_rtg_token_is_the_target_in_training_and_v_when_acting"
STAGE1_LOSS_IS_DIFFUSION_PLUS_KL_PLUS_ZFORCE = f"{METHOD}::test_stage1_loss_is_diffusion_plus_kl_plus_zforce"
STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS = f"{METHOD}::test_stage2_loss_is_the_papers_equations"
STATE_DROPOUT_MASKS_THE_DECODERS_STATE = f"{METHOD}::test_state_dropout_masks_the_decoders_state"
MISH = f"{METHOD}::test_mish_is_mish_in_training_and_on_large_inputs_when_acting"
CHAINS_MODE = f"{POLICY}::test_chains_mode_picks_the_group_nearest_the_mean_and_keeps_one_cloud_at_its_mean"
CHAINS_BANDWIDTH = (f"{POLICY}::"
                    "test_chains_bandwidth_is_the_median_squared_distance_to_the_ceil_m_over_4th_nearest_chain")
DECODE_AGGREGATE = f"{POLICY}::test_decode_aggregate_mode_decodes_the_mode_of_the_same_chains"
TRACED_ACTS_AS_EAGER = "tests/test_traced.py::test_traced_acting_gives_the_eager_actions"
TRACES_FOLLOW = "tests/test_traced.py::test_traces_follow_new_weights_and_acting_settings"
ZFORCE_IGNORES_PADDED_STEPS = f"{METHOD}::test_zforce_ignores_padded_steps"
ZFORCE_CAP = f"{METHOD}::test_zforce_cap_stops_the_barrier_above_max_norm"
ZFORCE_CAP_WIRING = f"{METHOD}::test_policy_passes_zforce_max_norm_to_the_barrier"
MIXTURE_PLANNER_BY_HAND = f"{METHOD}::test_mixture_planner_head_nll_and_kl_bound_by_hand"
MIXTURE_CEM = f"{METHOD}::test_mixture_cem_searches_inside_each_component_and_skips_light_ones"
MIXTURE_ACTING = f"{METHOD}::test_mixture_planner_acts_from_its_best_eligible_component"
MIXTURE_ROWS = f"{METHOD}::test_mixture_cem_keeps_each_rows_components_and_states_apart"
CQL_PROPOSALS = f"{METHOD}::test_cql_proposals_are_perturbed_data_then_prior_then_head_samples"
CQL_PROPOSAL_SOURCES = f"{METHOD}::test_cql_proposals_draw_only_the_chosen_sources_in_their_order"
SUPPORT_CLOSENESS = f"{METHOD}::test_support_closeness_is_one_on_data_latents_of_nearby_states_and_zero_off_them"
HINGE_SUPPORT = f"{METHOD}::test_hinges_leave_out_the_proposals_on_the_support"
SUPPORT_SOFT_MAXIMUM = f"{METHOD}::test_soft_maximum_leaves_out_the_proposals_on_the_support"
DIFFUSION_LOSS = f"{METHOD}::test_diffusion_loss_is_the_noise_error_over_unpadded_steps"
FORWARD_PROCESS = f"{METHOD}::test_forward_process_and_one_step_prediction_by_hand"
ZFORCE_BY_HAND = f"{METHOD}::test_zforce_is_the_barrier_on_the_one_step_prediction_at_the_middle_step"
AWR_PLANNER_LOSS = f"{METHOD}::test_awr_planner_loss_is_weighted_nll_plus_kl"
POSTERIOR_PADDING = f"{METHOD}::test_posterior_reads_the_last_real_step_of_a_padded_segment"
CEM_REFIT = f"{METHOD}::test_cem_refits_to_its_elites_with_the_std_floor"
PREDICT_CHUNK_BOUNDS = f"{POLICY}::test_predict_action_chunk_shape_and_bounds"
STD_FLOOR = "tests/test_processor.py::test_floor_raises_only_the_small_state_stds"
STD_FLOOR_PIPELINE = ("tests/test_processor.py::"
                      "test_pipeline_standardizes_with_the_floored_std_and_the_checkpoint_keeps_it")
STAGE1_WIRING = f"{METHOD}::test_stage1_loss_feeds_eq5_and_the_kl_from_the_window"
MAZE = "tests/test_pointmaze.py"
DICT_OBSERVATION_RULE = f"{MAZE}::test_dict_observation_rule"
GOAL_RADIUS = f"{MAZE}::test_goal_radius_is_half_a_cell_by_hand"
COLLECTOR_SEGMENTS = f"{MAZE}::test_collector_frames_reward_and_segments"
MINARI_ROUND_TRIP = f"{MAZE}::test_minari_round_trip_is_the_collected_data_frame_for_frame"
WAYPOINT_CONTROLLER = f"{MAZE}::test_waypoint_controller_by_hand"
UMAZE_BY_HAND = f"{MAZE}::test_umaze_distances_path_and_starts_by_hand"
STITCHING_CHECK = f"{MAZE}::test_stitching_check_by_hand"
POINTMAZE_SPARSE = f"{MAZE}::test_gymnasium_robotics_pointmaze_spec_with_its_sparse_reward"
VISION = "tests/test_vision.py"
CAMERAS_FROZEN_IN_STAGE2 = f"{VISION}::test_camera_encoder_trains_in_stage1_and_is_frozen_in_stage2"
CROPS_RANDOM_IN_TRAINING_ONLY = f"{VISION}::test_image_encoder_crops_randomly_in_training_only"
CENTRE_CROP = f"{VISION}::test_centre_crop_by_hand"
RANDOM_CROP = f"{VISION}::test_random_crop_takes_one_window_per_image"
EARLY_CLOSE_TEST = "tests/test_robosuite_env.py::test_early_close_misses_once_then_grasps"
METAWORLD_REPLAY = "tests/test_metaworld.py::test_collector_records_lerobot_envs_observations_and_the_noisy_expert"
RESIZE_BY_HAND = f"{VISION}::test_resize_is_antialiased_bilinear_by_hand"
RESIZE_ENV_FRAMES = f"{VISION}::test_resize_shape_takes_env_frames_of_another_size"
CAMERA_FEATURES_IN_THE_STATE = f"{VISION}::test_camera_features_join_the_state_every_module_reads"
STATE_ONLY_AS_BEFORE = f"{VISION}::test_state_only_policy_trains_and_acts_as_before_cameras"
CAMERA_ACTING_CENTRE_CROP = f"{VISION}::test_camera_policy_acts_deterministically_on_the_centre_crop"
BATCH_NORM_FROZEN = f"{VISION}::test_batch_norm_statistics_are_frozen_in_stage2"


@dataclass(frozen=True)
class Mutation:
    name: str
    file: str
    old: str
    new: str
    tests: tuple[str, ...]


MUTATIONS = [
    Mutation("cql_gap_zero", "lerobot_gralp/critics.py",
             "hinge = (q_proposals - reference.unsqueeze(-1)).clamp(min=0.0)",
             "hinge = torch.zeros_like(q_proposals)",
             (CONSERVATIVE_GAP_VALUES_AND_GRADIENTS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("soft_maximum_gap_zero", "lerobot_gralp/critics.py",
             "return temperature * torch.logsumexp(both, dim=-1) - data",
             "return torch.zeros_like(data)",
             (CONSERVATIVE_GAP_VALUES_AND_GRADIENTS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,
              SOFT_MAXIMUM_LOCAL_PROPOSALS)),
    Mutation("soft_maximum_data_term_detached", "lerobot_gralp/critics.py",
             'data = q_data if estimator == "logsumexp" else q_data.detach()', "data = q_data.detach()",
             (CONSERVATIVE_GAP_VALUES_AND_GRADIENTS, SOFT_MAXIMUM_FIXED_POINT)),
    Mutation("cql_gap_dropped_in_wiring", "lerobot_gralp/modeling_gralp.py",
             "l_q1, td1, gap1 = cql_q_loss(q1, y, gap_1, c.cql_alpha, td_weight)",
             "l_q1, td1, gap1 = cql_q_loss(q1, y, None, c.cql_alpha, td_weight)",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("hinge_pushes_the_data_latent", "lerobot_gralp/critics.py",
             'reference = q_data.detach() if estimator == "hinge"', 'reference = q_data if estimator == "hinge"',
             (CONSERVATIVE_GAP_VALUES_AND_GRADIENTS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS, MEAN_AND_HINGE_FIXED_POINTS)),
    Mutation("mean_data_term_detached", "lerobot_gralp/critics.py",
             "return q_proposals.mean(dim=-1) - q_data\n", "return q_proposals.mean(dim=-1) - q_data.detach()\n",
             (CONSERVATIVE_GAP_VALUES_AND_GRADIENTS, MEAN_AND_HINGE_FIXED_POINTS)),
    Mutation("expectile_is_mse", "lerobot_gralp/critics.py",
             "w = torch.where(u < 0, 1.0 - expectile, expectile)", "w = torch.full_like(u, 0.5)",
             (EXPECTILE_LOSS_WEIGHTS_THE_TWO_SIDES, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("tracing_advances_the_rng", "lerobot_gralp/traced.py",
             "with warnings.catch_warnings(), torch.random.fork_rng(devices=accelerators, device_type=device_type):",
             "with warnings.catch_warnings():",
             (TRACED_ACTS_AS_EAGER,)),
    Mutation("traces_kept_across_acting_settings", "lerobot_gralp/modeling_gralp.py",
             "        self._traced.clear()\n        self._acting = {", "        self._acting = {", (TRACES_FOLLOW,)),
    Mutation("trace_key_without_settings", "lerobot_gralp/traced.py",
             "key = (name, settings, torch.is_autocast_enabled(),", "key = (name, torch.is_autocast_enabled(),",
             (TRACES_FOLLOW,)),
    Mutation("trace_key_without_decode_aggregate", "lerobot_gralp/modeling_gralp.py",
             "c.num_inference_steps, c.decode_aggregate)", "c.num_inference_steps)", (TRACES_FOLLOW,)),
    Mutation("chains_mode_starts_at_a_chain", "lerobot_gralp/cdae.py", "    mode = x.mean(dim=1)\n",
             "    mode = x[:, 0]\n", (CHAINS_MODE,)),
    Mutation("chains_bandwidth_floor_m_over_4", "lerobot_gralp/cdae.py", "k = -(-x.shape[1] // 4)",
             "k = x.shape[1] // 4", (CHAINS_BANDWIDTH,)),
    Mutation("decode_aggregate_ignored", "lerobot_gralp/cdae.py", 'if self.config.decode_aggregate == "mode":',
             "if False:", (DECODE_AGGREGATE,)),
    Mutation("mish_one_exp_wrong", "lerobot_gralp/nn_utils.py", "return n.div_(n + 2.0).mul_(x)",
             "return n.div_(n + 1.0).mul_(x)", (MISH,)),
    Mutation("cem_scores_with_max", "lerobot_gralp/critics.py",
             "        return torch.minimum(*qs)", "        return torch.maximum(*qs)", (CEM_SCORES,)),
    Mutation("cem_scores_without_the_state", "lerobot_gralp/critics.py",
             "h = F.linear(phi, w_phi, first.bias).unsqueeze(1)", "h = first.bias", (CEM_SCORES,)),
    Mutation("q_min_is_max", "lerobot_gralp/critics.py",
             "return torch.minimum(*self.q(state, z))", "return torch.maximum(*self.q(state, z))",
             (Q_MIN_IS_THE_ELEMENTWISE_MINIMUM, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("q_target_from_the_online_critic", "lerobot_gralp/modeling_gralp.py",
             "q_target = self.critic_target.q_min(s, z)", "q_target = self.critic.q_min(s, z).detach()",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("awr_weights_one", "lerobot_gralp/planner.py",
             "return torch.exp(advantage / temperature).clamp(max=clip)", "return torch.ones_like(advantage)",
             (AWR_WEIGHTS_ARE_EXP_ADVANTAGE_OVER_TEMPERATURE,
              STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("advantage_sign_flipped", "lerobot_gralp/modeling_gralp.py",
             "advantage = q_target - v.detach()", "advantage = v.detach() - q_target",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("causal_mask_removed", "lerobot_gralp/planner.py",
             "blocked = future[None] | is_pad[:, None, :]", "blocked = (future & False)[None] | is_pad[:, None, :]",
             (PLANNER_IS_CAUSAL_AND_IGNORES_PADDED_TOKENS,)),
    Mutation("kl_zero", "lerobot_gralp/cdae.py",
             "return kl_divergence(posterior, prior).mean()", "return 0.0 * kl_divergence(posterior, prior).mean()",
             (KL_IS_THE_CLOSED_FORM_GAUSSIAN_KL, ONLY_THE_KL_TRAINS_THE_PRIOR)),
    Mutation("kl_dropped_in_wiring", "lerobot_gralp/modeling_gralp.py",
             "loss = l_diff + c.beta_kl * l_kl", "loss = l_diff + 0.0 * l_kl",
             (ONLY_THE_KL_TRAINS_THE_PRIOR,)),
    Mutation("state_dropout_disabled", "lerobot_gralp/cdae.py",
             "return (torch.rand(n, 1, device=device) >= p_drop).float()", "return torch.ones(n, 1, device=device)",
             (STATE_DROPOUT_MASKS_THE_DECODERS_STATE,)),
    Mutation("use_state_dropout_ignored", "lerobot_gralp/modeling_gralp.py",
             "c.state_dropout if c.use_state_dropout else 0.0", "c.state_dropout",
             (STATE_DROPOUT_MASKS_THE_DECODERS_STATE,)),
    Mutation("dropped_state_reaches_the_decoder", "lerobot_gralp/cdae.py",
             "state * keep_state, keep_state, z", "state, keep_state, z",
             (STATE_DROPOUT_MASKS_THE_DECODERS_STATE,)),
    Mutation("polyak_reversed", "lerobot_gralp/critics.py", "t.lerp_(o, tau)", "t.lerp_(o, 1.0 - tau)",
             (POLYAK_MOVES_THE_TARGET_BY_TAU, POLYAK_UPDATE_MOVES_TARGET_ONLY_IN_STAGE2)),
    Mutation("terminal_bootstraps", "lerobot_gralp/critics.py",
             "bootstrap = (~ends_terminal).to(rewards.dtype)", "bootstrap = torch.ones_like(r_h)",
             (H_STEP_TARGET_AT_EPISODE_ENDS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("timeout_not_cut", "lerobot_gralp/critics.py",
             "n = torch.where(ends_timeout, n_valid - 1, n_valid)", "n = n_valid",
             (H_STEP_TARGET_AT_EPISODE_ENDS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("bootstrap_always_gamma_h", "lerobot_gralp/critics.py",
             "y = r_h + bootstrap * discount ** n.to(rewards.dtype) * v_next",
             "y = r_h + bootstrap * discount ** horizon * v_next",
             (H_STEP_TARGET_AT_EPISODE_ENDS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("cem_returns_the_planner_mean", "lerobot_gralp/cem.py",
             "best_z = torch.where(improved.unsqueeze(-1), elites[:, 0], best_z)", "best_z = best_z",
             (CEM_RETURNS_ITS_BEST_CANDIDATE,
              ACTING_DECODES_THE_CEM_LATENT_OR_THE_PLANNER_MEAN)),
    Mutation("acting_ignores_cems_latent", "lerobot_gralp/traced.py",
             "        z, _ = mixture_cem_refine(", "        z, _ = means[:, 0], mixture_cem_refine(",
             (ACTING_DECODES_THE_CEM_LATENT_OR_THE_PLANNER_MEAN,)),
    Mutation("use_cem_ignored", "lerobot_gralp/modeling_gralp.py",
             "        if not self.config.use_cem:  #", "        if False:  #",
             (ACTING_DECODES_THE_CEM_LATENT_OR_THE_PLANNER_MEAN,)),
    Mutation("mixture_kl_unweighted", "lerobot_gralp/planner.py",
             "return (weights * kl_divergence(plan.component_distribution, other_k)).sum(dim=-1)",
             "return kl_divergence(plan.component_distribution, other_k).mean(dim=-1)",
             (MIXTURE_PLANNER_BY_HAND,)),
    Mutation("mixture_head_logits_last", "lerobot_gralp/planner.py",
             "logits, params = out.split([self.components, self.components * 2 * self.latent_dim], dim=-1)",
             "params, logits = out.split([self.components * 2 * self.latent_dim, self.components], dim=-1)",
             (MIXTURE_PLANNER_BY_HAND,)),
    Mutation("mixture_cem_ignores_min_weight", "lerobot_gralp/cem.py",
             "return (weights >= min_weight) |", "return (weights >= 0.0) |",
             (MIXTURE_CEM, MIXTURE_ACTING, MIXTURE_ROWS)),
    Mutation("mixture_rows_mixed_up", "lerobot_gralp/cem.py",
             "z, best = cem_refine(score_components, means.reshape(b * k, d), stds.reshape(b * k, d), iterations,",
             "z, best = cem_refine(score_components, means.transpose(0, 1).reshape(b * k, d), stds.reshape(b * k, d), "
             "iterations,",
             (MIXTURE_ROWS,)),
    Mutation("mixture_cem_one_gaussian", "lerobot_gralp/cem.py",
             "    z, best = cem_refine(score_components, means.reshape(b * k, d), stds.reshape(b * k, d), iterations,",
             "    means, stds = (weights[..., None] * means).sum(1, keepdim=True).expand(-1, k, -1), stds\n"
             "    z, best = cem_refine(score_components, means.reshape(b * k, d), stds.reshape(b * k, d), iterations,",
             (MIXTURE_CEM,)),
    Mutation("critic_ignore_decodes_the_mixture_mean", "lerobot_gralp/modeling_gralp.py",
             "return heaviest_component(weights, means)[0]",
             "return (weights[..., None] * means).sum(dim=1)",
             (MIXTURE_ACTING,)),
    Mutation("cem_first_round_without_floor", "lerobot_gralp/cem.py",
             "    std = std.clamp(min=min_std)  # the planner's std", "    std = std  # the planner's std",
             (CEM_FIRST_ROUND_USES_THE_STD_FLOOR,)),
    Mutation("ddim_ignores_z", "lerobot_gralp/cdae.py",
             "state.repeat(steps, 1), z.repeat(steps, 1),",
             "state.repeat(steps, 1), torch.zeros_like(z).repeat(steps, 1),",
             (DECODE_IS_DDIM_OF_THE_DENOISER_GIVEN_S_AND_Z,)),
    Mutation("zforce_unmasked", "lerobot_gralp/cdae.py",
             "v = v * (~action_is_pad).unsqueeze(-1).to(v.dtype)", "v = v",
             (ZFORCE_IGNORES_PADDED_STEPS,)),
    Mutation("zforce_cap_ignored", "lerobot_gralp/cdae.py",
             "barrier_norm = jac_norm if max_norm is None else jac_norm.clamp(max=max_norm)", "barrier_norm = jac_norm",
             (ZFORCE_CAP,)),
    Mutation("zforce_cap_not_passed", "lerobot_gralp/modeling_gralp.py",
             "c.zforce_eps, c.zforce_max_norm,", "c.zforce_eps, None,",
             (ZFORCE_CAP_WIRING,)),
    Mutation("use_zforce_ignored", "lerobot_gralp/modeling_gralp.py",
             "if c.use_zforce and c.zforce_weight > 0 and torch.is_grad_enabled():", "if False:",
             (STAGE1_LOSS_IS_DIFFUSION_PLUS_KL_PLUS_ZFORCE,)),
    Mutation("use_zforce_false_ignored", "lerobot_gralp/modeling_gralp.py",
             "if c.use_zforce and c.zforce_weight > 0 and torch.is_grad_enabled():",
             "if c.zforce_weight > 0 and torch.is_grad_enabled():",
             (ZFORCE_ABLATION,)),
    Mutation("previous_skill_is_the_cem_latent", "lerobot_gralp/modeling_gralp.py",
             "if self._steps_since_plan != self.config.action_steps:", "if True:",
             (PREVIOUS_SKILL,)),
    Mutation("receding_horizon_queues_the_last_actions", "lerobot_gralp/modeling_gralp.py",
             "self._queue.extend(chunk[:, : self.config.action_steps].transpose(0, 1))",
             "self._queue.extend(chunk.transpose(0, 1))", (RECEDING_HORIZON,)),
    Mutation("receding_horizon_tokens_k_steps_apart", "lerobot_gralp/modeling_gralp.py",
             "return ctx if stride == 1 else {k: v[:, ::stride] for k, v in ctx.items()}",
             "return {k: v[:, -c.planner_context:] for k, v in ctx.items()}", (RECEDING_HORIZON,)),
    Mutation("oldest_token_keeps_its_previous_skill", "lerobot_gralp/modeling_gralp.py",
             'ctx["has_prev"][:, 0] = False', "pass", (RECEDING_HORIZON,)),
    Mutation("receding_horizon_partial_skill_is_the_cem_latent", "lerobot_gralp/modeling_gralp.py",
             "return None  # the H steps before this boundary",
             "return self._last_z  # the H steps before this boundary",
             (RECEDING_HORIZON,)),
    Mutation("use_cql_ignored", "lerobot_gralp/modeling_gralp.py",
             "if c.use_cql and c.cql_alpha > 0:", "if c.cql_alpha > 0:",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("horizon_one_gets_two_frames_of_history", "lerobot_gralp/configuration_gralp.py",
             "return (self.planner_context - 1) * self.horizon",
             "return (self.planner_context - 1) * max(self.horizon, 2)",
             (HORIZON_ONE,)),
    Mutation("rtg_token_not_the_target", "lerobot_gralp/modeling_gralp.py",
             "plan = self.plan_over_window(w, z, rtg=y if c.use_rtg else None)",
             "plan = self.plan_over_window(w, z, rtg=torch.zeros_like(y) if c.use_rtg else None)",
             (RTG_TOKEN,)),
    Mutation("rtg_token_not_v_when_acting", "lerobot_gralp/modeling_gralp.py",
             'ctx["rtg"][:, -1] = self.critic.v(state)', 'ctx["rtg"][:, -1] = 0.0',
             (RTG_TOKEN,)),
    Mutation("prior_proposals_are_the_head", "lerobot_gralp/critics.py",
             "drawn.append(sample_n(prior, n))", "drawn.append(sample_n(proposal, n))",
             (CQL_PROPOSALS, CQL_PROPOSAL_SOURCES)),
    Mutation("proposal_noise_ignored", "lerobot_gralp/critics.py",
             "drawn.append(z_data.unsqueeze(-2) + noise_std * torch.randn(",
             "drawn.append(z_data.unsqueeze(-2) + 0.0 * torch.randn(", (CQL_PROPOSALS, CQL_PROPOSAL_SOURCES)),
    Mutation("proposal_sources_ignored", "lerobot_gralp/critics.py",
             'if "prior" in sources:', "if True:", (CQL_PROPOSAL_SOURCES,)),
    Mutation("cql_proposals_from_the_head_in_wiring", "lerobot_gralp/modeling_gralp.py",
             "mu = cql_proposals(z, behaviour, detached(proposal),",
             "mu = cql_proposals(z, detached(proposal), detached(proposal),", (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("support_closeness_state_kernel_ignored", "lerobot_gralp/critics.py",
             "near = torch.exp(-torch.cdist(sb, sb, compute_mode=exact).pow(2) / (2 * state_width**2))",
             "near = torch.ones(len(sb), len(sb))", (SUPPORT_CLOSENESS,)),
    Mutation("support_closeness_counts_padding", "lerobot_gralp/critics.py",
             "near = near * valid.flatten().to(near.dtype)", "near = near", (SUPPORT_CLOSENESS,)),
    Mutation("support_closeness_mean_not_max", "lerobot_gralp/critics.py",
             "return (near.unsqueeze(1) * on).amax(dim=-1)", "return (near.unsqueeze(1) * on).mean(dim=-1)",
             (SUPPORT_CLOSENESS,)),
    Mutation("support_closeness_not_in_the_soft_maximum", "lerobot_gralp/critics.py",
             "both = both.masked_fill(torch.cat([on_support,", "both = both.masked_fill(torch.cat([on_support & False,",
             (SUPPORT_SOFT_MAXIMUM,)),
    Mutation("hinge_keeps_the_proposals_on_the_support", "lerobot_gralp/critics.py",
             "hinge = hinge.masked_fill(on_support, 0.0)", "hinge = hinge", (HINGE_SUPPORT,
                                                                             STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("cql_on_support_counts_padding", "lerobot_gralp/modeling_gralp.py",
             'info["cql_on_support"] = on_support[mask].float().mean().item()',
             'info["cql_on_support"] = on_support.float().mean().item()', (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("support_closeness_not_passed", "lerobot_gralp/modeling_gralp.py",
             "on_support = None if c.cql_support_width is None else support_closeness(",
             "on_support = None if True else support_closeness(", (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("proposal_sources_not_passed", "lerobot_gralp/modeling_gralp.py",
             "c.cql_noise_std,\n                             c.cql_proposal_sources)", "c.cql_noise_std)",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("expectile_unweighted", "lerobot_gralp/critics.py",
             "return (weight * w * u.pow(2)).sum() / weight.sum().clamp(min=1.0)", "return (w * u.pow(2)).mean()",
             (EXPECTILE_LOSS_WEIGHTS_THE_TWO_SIDES, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("awr_kl_weight_ignored", "lerobot_gralp/planner.py",
             "(weights * nll + kl_weight * kl)", "(weights * nll + kl)",
             (AWR_PLANNER_LOSS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("awr_padding_ignored", "lerobot_gralp/planner.py",
             "    v = valid.to(z_data.dtype)\n", "    v = torch.ones_like(valid, dtype=z_data.dtype)\n",
             (AWR_PLANNER_LOSS, STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS)),
    Mutation("proposal_matching_unmasked", "lerobot_gralp/planner.py",
             "    v = valid.to(proposal.mean.dtype)\n", "    v = torch.ones_like(valid, dtype=proposal.mean.dtype)\n",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("diffusion_loss_unmasked", "lerobot_gralp/cdae.py",
             "    valid = (~action_is_pad).float()\n    return (err * valid)",
             "    valid = torch.ones_like(action_is_pad).float()\n    return (err * valid)", (DIFFUSION_LOSS,)),
    Mutation("diffusion_mask_dropped_in_wiring", "lerobot_gralp/modeling_gralp.py",
             "z, keep), noise, action_is_pad)", "z, keep), noise, None)", (DIFFUSION_LOSS,)),
    Mutation("predict_clean_roots_swapped", "lerobot_gralp/cdae.py",
             "return (noisy - (1.0 - abar).sqrt() * eps) / abar.sqrt()",
             "return (noisy - abar.sqrt() * eps) / (1.0 - abar).sqrt()", (FORWARD_PROCESS, ZFORCE_BY_HAND)),
    Mutation("zforce_at_the_first_step", "lerobot_gralp/cdae.py",
             "cdae.config.num_train_timesteps // 2,", "0,", (ZFORCE_BY_HAND,)),
    Mutation("reward_scale_ignored", "lerobot_gralp/modeling_gralp.py",
             "rewards.reshape(b, length, c.horizon) * c.reward_scale", "rewards.reshape(b, length, c.horizon)",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("posterior_reads_the_last_step", "lerobot_gralp/cdae.py",
             "last = out[torch.arange(out.shape[0], device=out.device), n_valid - 1]", "last = out[:, -1]",
             (POSTERIOR_PADDING,)),
    Mutation("cem_refit_unfloored", "lerobot_gralp/cem.py",
             "std = elites.std(dim=1, unbiased=False).clamp(min=min_std) if n_elites > 1",
             "std = elites.std(dim=1, unbiased=False) if n_elites > 1", (CEM_REFIT,)),
    Mutation("cem_refit_sample_std", "lerobot_gralp/cem.py",
             "std = elites.std(dim=1, unbiased=False).clamp(min=min_std) if n_elites > 1",
             "std = elites.std(dim=1, unbiased=True).clamp(min=min_std) if n_elites > 1", (CEM_REFIT,)),
    Mutation("ddim_unclipped", "lerobot_gralp/cdae.py",
             "x0 = ((x - sqrt_1m_abar * eps) / sqrt_abar).clamp_(-clip, clip)",
             "x0 = ((x - sqrt_1m_abar * eps) / sqrt_abar)",
             (DECODE_IS_DDIM_OF_THE_DENOISER_GIVEN_S_AND_Z, PREDICT_CHUNK_BOUNDS)),
    Mutation("uninformative_segments_fit", "lerobot_gralp/critics.py",
             "    weight = (n > 0).to(rewards.dtype)\n", "    weight = torch.ones_like(r_h)\n",
             (H_STEP_TARGET_AT_EPISODE_ENDS,)),
    Mutation("std_floor_ignored", "lerobot_gralp/processor_gralp.py",
             "torch.clamp(std, min=config.state_std_floor)", "std", (STD_FLOOR,)),
    Mutation("std_floor_ignored_for_array_stats", "lerobot_gralp/processor_gralp.py",
             "np.maximum(np.asarray(std), config.state_std_floor))", "np.asarray(std))",
             (STD_FLOOR, STD_FLOOR_PIPELINE)),
    Mutation("zforce_reaches_the_encoder", "lerobot_gralp/cdae.py",
             "z = z.detach().requires_grad_(True)", "z = z.requires_grad_(True)", (ZFORCE_BY_HAND,)),
    Mutation("stage1_kl_reversed", "lerobot_gralp/modeling_gralp.py",
             "l_kl = kl_loss(posterior, prior)", "l_kl = kl_loss(prior, posterior)", (STAGE1_WIRING,)),
    Mutation("stage1_predicts_the_actions", "lerobot_gralp/modeling_gralp.py",
             "z, keep), noise, action_is_pad)", "z, keep), actions, action_is_pad)", (STAGE1_WIRING,)),
    Mutation("stage1_decodes_the_posterior_mean", "lerobot_gralp/modeling_gralp.py",
             "        z = posterior.rsample()\n", "        z = posterior.mean\n", (STAGE1_WIRING,)),
    Mutation("stage1_state_is_the_segment_end", "lerobot_gralp/modeling_gralp.py",
             "s0 = w.boundary[:, :-1][valid]  # (N, S) segment start states",
             "s0 = w.boundary[:, 1:][valid]  # (N, S) segment start states", (STAGE1_WIRING,)),
    Mutation("denoiser_ignores_the_step", "lerobot_gralp/cdae.py",
             "torch.cat([timestep_embedding(k, self.k_dim),", "torch.cat([timestep_embedding(0 * k, self.k_dim),",
             (STAGE1_WIRING,)),
    Mutation("v_next_from_the_online_critic", "lerobot_gralp/modeling_gralp.py",
             "self.critic_target.v(w.boundary[:, 1:])", "self.critic.v(w.boundary[:, 1:]).detach()",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    Mutation("v_next_at_the_segment_start", "lerobot_gralp/modeling_gralp.py",
             "self.critic_target.v(w.boundary[:, 1:])", "self.critic_target.v(w.boundary[:, :-1])",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS, HORIZON_ONE)),
    Mutation("awr_advantage_from_the_target_v", "lerobot_gralp/modeling_gralp.py",
             "advantage = q_target - v.detach()", "advantage = q_target - self.critic_target.v(s)",
             (STAGE2_LOSS_IS_THE_PAPERS_EQUATIONS,)),
    # the stitching test's data and env (tests/test_pointmaze.py)
    Mutation("goal_keys_swapped", "lerobot_gralp/data/layout.py",
             "rest = [k for k in GOAL_KEYS if k in keys]", "rest = [k for k in reversed(GOAL_KEYS) if k in keys]",
             (DICT_OBSERVATION_RULE,)),
    Mutation("goal_radius_045", "lerobot_gralp/envs/pointmaze_env.py", "GOAL_RADIUS = 0.5", "GOAL_RADIUS = 0.45",
             (GOAL_RADIUS,)),
    Mutation("collector_segments_too_long", "lerobot_gralp/data/pointmaze.py",
             "if 1 <= d <= max_segment)", "if 1 <= d <= max_segment + 3)", (COLLECTOR_SEGMENTS,)),
    # the flawed demos of gralp-collect --early-close (lerobot_gralp/data/scripted.py)
    Mutation("early_close_twice_as_high", "lerobot_gralp/data/scripted.py",
             "if self._early_left > 0 and eef[2] <= target[2] + EARLY_CLOSE:",
             "if self._early_left > 0 and eef[2] <= target[2] + 2 * EARLY_CLOSE:", (EARLY_CLOSE_TEST,)),
    Mutation("early_close_grasps_at_the_object", "lerobot_gralp/data/scripted.py",
             "        if self._grasp_at is not None:\n            target = self._grasp_at\n", "",
             (EARLY_CLOSE_TEST,)),
    Mutation("early_close_retry_keeps_the_flawed_spot", "lerobot_gralp/data/scripted.py",
             '            self._advance("lift")\n            self._grasp_at = None\n',
             '            self._advance("lift")\n',
             (EARLY_CLOSE_TEST,)),
    Mutation("early_close_not_passed", "lerobot_gralp/data/collect.py",
             "pause_prob=pause_prob, early_close=early_close)", "pause_prob=pause_prob)",
             ("tests/test_robosuite_data.py::test_collector_early_close_records_flawed_attempts",)),
    Mutation("minari_version_of_another_env", "lerobot_gralp/data/minari.py",
             "version = inferred_version if inferred == env else None", "version = env_spec_version(spec_id)",
             ("tests/test_d4rl_data.py::test_minari_door_reward_convention_ignores_another_envs_version",)),
    Mutation("minari_id_without_version_reaches_minari", "lerobot_gralp/data/pointmaze.py",
             'if match is None or match.group("version") is None:', "if match is None:",
             (f"{MAZE}::test_malformed_minari_dataset_id_is_bad_input",)),
    Mutation("minari_reset_info_kept", "lerobot_gralp/data/minari.py",
             "success = success[1:] if len(success) == n + 1 else success",
             "success = success[:-1] if len(success) == n + 1 else success", (MINARI_ROUND_TRIP,)),
    Mutation("waypoint_damping_sign", "lerobot_gralp/envs/maze.py",
             "self.kp * (target - position) - self.kd * velocity", "self.kp * (target - position) + self.kd * velocity",
             (WAYPOINT_CONTROLLER,)),
    Mutation("evaluation_starts_at_the_segment_length", "lerobot_gralp/envs/maze.py",
             "if d > limit)", "if d >= limit)", (UMAZE_BY_HAND,)),
    Mutation("stitching_check_by_segment_ends", "lerobot_gralp/data/pointmaze.py",
             "reach, length = max(reach, *farthest), max(length, *to_end)",
             "reach, length = max(reach, *to_end), max(length, *to_end)", (STITCHING_CHECK,)),
    Mutation("segment_without_its_arrival_frame", "lerobot_gralp/data/pointmaze.py",
             "cells = [maze.xy_to_cell(p) for p in positions[a : b + 1]]",
             "cells = [maze.xy_to_cell(p) for p in positions[a:b]]", (STITCHING_CHECK,)),
    Mutation("sparse_refusal_for_every_env", "lerobot_gralp/data/minari.py",
             "    if m is None:  # other envs' sparse rewards",
             "    if m is None and False:  # other envs' sparse rewards", (POINTMAZE_SPARSE,)),
    # cameras (tests/test_vision.py)
    Mutation("camera_encoder_trains_in_stage2", "lerobot_gralp/modeling_gralp.py",
             "torch.is_grad_enabled() and self.training and self.stage == 1",
             "torch.is_grad_enabled() and self.training", (CAMERAS_FROZEN_IN_STAGE2,)),
    Mutation("random_crops_when_acting", "lerobot_gralp/vision.py",
             "random=self.training and self.crop_is_random", "random=self.crop_is_random",
             (CROPS_RANDOM_IN_TRAINING_ONLY, CAMERA_ACTING_CENTRE_CROP)),
    Mutation("camera_encoder_in_training_mode_in_stage2", "lerobot_gralp/modeling_gralp.py",
             "self.cameras.train(learning)", "self.cameras.train(mode)", (BATCH_NORM_FROZEN,)),
    Mutation("centre_crop_rounded_up", "lerobot_gralp/vision.py",
             "top, left = (h - ch) // 2, (w - cw) // 2", "top, left = (h - ch + 1) // 2, (w - cw) // 2",
             (CENTRE_CROP,)),
    Mutation("random_crop_rows_and_columns_swapped", "lerobot_gralp/vision.py",
             "return images[batch, :, rows, cols].permute(0, 3, 1, 2)",
             "return images[batch, :, rows, cols].permute(0, 3, 2, 1)", (RANDOM_CROP,)),
    Mutation("resize_without_antialias", "lerobot_gralp/vision.py",
             "interpolation=tvf.InterpolationMode.BILINEAR, antialias=True)",
             "interpolation=tvf.InterpolationMode.BILINEAR, antialias=False)", (RESIZE_BY_HAND,)),
    Mutation("env_frames_subsampled_not_resized", "lerobot_gralp/vision.py",
             "x = resize(images, self.resize_shape) if self.resize_shape is not None else images",
             "x = images[..., ::2, ::2] if self.resize_shape is not None else images", (RESIZE_ENV_FRAMES,)),
    Mutation("metaworld_time_outs_terminal", "lerobot_gralp/data/metaworld.py",
             "**reward_done_success(np.asarray(rewards), success,", "**reward_done_success(np.asarray(rewards), True,",
             (METAWORLD_REPLAY,)),
    Mutation("metaworld_noise_unseeded", "lerobot_gralp/data/metaworld.py",
             "rng = np.random.default_rng(seed)", "rng = np.random.default_rng()", (METAWORLD_REPLAY,)),
    Mutation("camera_features_dropped", "lerobot_gralp/modeling_gralp.py",
             "return torch.cat([state, images], dim=-1)", "return torch.cat([state, 0 * images], dim=-1)",
             (CAMERA_FEATURES_IN_THE_STATE,)),
    Mutation("state_only_policy_changed", "lerobot_gralp/modeling_gralp.py",
             "self.cameras = CameraEncoder(config) if config.image_keys else None",
             "self.cameras = None; torch.rand(1)", (STATE_ONLY_AS_BEFORE,)),
]

COPIED = ("lerobot_gralp", "lerobot_policy_gralp", "tests", "pyproject.toml")


def scratch_copy(dest: Path) -> None:
    for name in COPIED:
        src = REPO / name
        if src.is_dir():
            shutil.copytree(src, dest / name, ignore=shutil.ignore_patterns("__pycache__", "generated"))
        else:
            shutil.copy2(src, dest / name)


def run_tests(root: Path, tests: tuple[str, ...]) -> tuple[int, str]:
    env = {**os.environ, "PYTHONPATH": str(root), "OMP_NUM_THREADS": os.environ.get("OMP_NUM_THREADS", "1")}
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-x", "-p", "no:cacheprovider", *tests], cwd=root,
                          env=env, capture_output=True, text=True, timeout=900)
    return proc.returncode, proc.stdout + proc.stderr


def check(mutation: Mutation | None, tests: tuple[str, ...]) -> tuple[str, str]:
    """('caught' | 'missed' | 'broken' | 'passed', tail of the pytest output) for one mutation (None: unchanged)."""
    with tempfile.TemporaryDirectory(prefix="gralp_mutant_") as tmp:
        root = Path(tmp)
        scratch_copy(root)
        if mutation is not None:
            path = root / mutation.file
            text = path.read_text()
            if text.count(mutation.old) != 1:
                return "stale", f"{mutation.file}: the replaced text occurs {text.count(mutation.old)} times"
            path.write_text(text.replace(mutation.old, mutation.new))
        where = subprocess.run([sys.executable, "-c", "import lerobot_gralp; print(lerobot_gralp.__file__)"],
                               cwd=root, env={**os.environ, "PYTHONPATH": str(root)}, capture_output=True, text=True)
        if not where.stdout.strip().startswith(str(root)):
            raise RuntimeError(f"the scratch copy is not the one imported: {where.stdout or where.stderr}")
        rc, log = run_tests(root, tests)
    last = log.strip().splitlines()[-1] if log.strip() else ""
    if rc == 0:
        return ("passed" if mutation is None else "missed"), last
    if " failed" in last and "error" not in last:
        return "caught", last
    return "broken", log[-1500:]


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("-k", default="", help="only mutations whose name contains this")
    args = parser.parse_args()
    chosen = [m for m in MUTATIONS if args.k in m.name]
    if not chosen:  # else pytest would get no test ids and collect the whole suite
        parser.error(f"no mutation's name contains {args.k!r}")
    all_tests = tuple(dict.fromkeys(t for m in chosen for t in m.tests))
    start = time.perf_counter()
    status, last = check(None, all_tests)
    print(f"unchanged code: {status} ({last})", flush=True)
    if status != "passed":
        return 1
    missed = 0
    for m in chosen:
        status, last = check(m, m.tests)
        missed += status != "caught"
        print(f"{m.name:40s} {status:7s} {last}", flush=True)
    print(f"{len(chosen) - missed} of {len(chosen)} mutations caught in {time.perf_counter() - start:.0f} s")
    return 1 if missed else 0


if __name__ == "__main__":
    sys.exit(main())
