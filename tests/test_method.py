"""GRALP's math against values worked out by hand on tiny inputs: each loss, each mechanism, each Table-2 switch.

These tests are written so that an error in the method makes one of them fail. Each change below was made to the
code on purpose and the tests named for it failed; ``python scripts/check_mutations.py`` makes every change again
in a scratch copy of the repository and checks that its tests fail (106 of 106 caught in one run on 2026-12-25, in
24 minutes beside one or two other runs; the five ``support_closeness_*`` below, added after it, each caught when
run alone with ``-k``, as were ``hinge_keeps_the_proposals_on_the_support`` and ``cql_on_support_counts_padding``
and the six ``minari_*`` / ``early_close_*`` of the data code, added later; some catch errors in the data, env and
camera code, in the test files named beside them).
``test_every_mutation_is_listed_here`` keeps this list and the script's in step.

Each change (its name in ``scripts/check_mutations.py``), and the tests that catch it:

- ``cql_gap_zero``, the CQL gap set to 0: ``test_conservative_gap_values_and_gradients``,
  ``test_stage2_loss_is_the_papers_equations``
- ``soft_maximum_gap_zero``, the default estimator's (the soft maximum's) gap set to 0:
  ``test_conservative_gap_values_and_gradients``, ``test_stage2_loss_is_the_papers_equations``,
  ``test_soft_maximum_cql_keeps_the_modes_apart_when_proposals_stay_local``
- ``soft_maximum_data_term_detached``, the soft maximum's gap gives Q(s, z_D) no gradient (as
  ``logsumexp_detached``): ``test_conservative_gap_values_and_gradients``,
  ``test_soft_maximum_cql_ties_the_better_in_support_modes_of_one_state``
- ``cql_gap_dropped_in_wiring``, the stage-2 loss drops the CQL gap: ``test_stage2_loss_is_the_papers_equations``
- ``hinge_pushes_the_data_latent``, the hinge estimator lets its gradient reach Q(s, z_D):
  ``test_conservative_gap_values_and_gradients``, ``test_stage2_loss_is_the_papers_equations``,
  ``test_mean_and_hinge_cql_fixed_points_on_one_state``
- ``mean_data_term_detached``, the literal mean of Eq. 10 with Q(s, z_D) detached:
  ``test_conservative_gap_values_and_gradients``, ``test_mean_and_hinge_cql_fixed_points_on_one_state``
- ``expectile_is_mse``, expectile replaced by plain MSE: ``test_expectile_loss_weights_the_two_sides``,
  ``test_stage2_loss_is_the_papers_equations``
- ``q_min_is_max``, ``q_min`` takes the max of Q1 and Q2: ``test_q_min_is_the_elementwise_minimum``,
  ``test_stage2_loss_is_the_papers_equations``
- ``cem_scores_with_max``, CEM's candidate scores take the max of Q1 and Q2:
  ``test_cem_scores_each_candidate_by_q_min_of_its_state``
- ``cem_scores_without_the_state``, CEM's candidate scores drop the state's share of the first layer:
  ``test_cem_scores_each_candidate_by_q_min_of_its_state``
- ``tracing_advances_the_rng``, making an acting trace consumes CEM's random draws:
  ``test_traced_acting_gives_the_eager_actions`` (test_traced.py)
- ``traces_kept_across_acting_settings``, ``set_acting`` keeps the traces made with the old settings:
  ``test_traces_follow_new_weights_and_acting_settings`` (test_traced.py)
- ``trace_key_without_settings``, a trace reused after a CEM setting changed:
  ``test_traces_follow_new_weights_and_acting_settings`` (test_traced.py)
- ``trace_key_without_decode_aggregate``, a decode trace reused after ``decode_aggregate`` changed:
  ``test_traces_follow_new_weights_and_acting_settings`` (test_traced.py)
- ``chains_mode_starts_at_a_chain``, the decode's mode shifted from the first chain instead of the chains' mean:
  ``test_chains_mode_picks_the_group_nearest_the_mean_and_keeps_one_cloud_at_its_mean`` (test_policy.py)
- ``chains_bandwidth_floor_m_over_4``, the mode's bandwidth from the floor(M / 4)-th nearest chain:
  ``test_chains_bandwidth_is_the_median_squared_distance_to_the_ceil_m_over_4th_nearest_chain`` (test_policy.py)
- ``decode_aggregate_ignored``, ``decode_aggregate="mode"`` still decodes the mean:
  ``test_decode_aggregate_mode_decodes_the_mode_of_the_same_chains`` (test_policy.py)
- ``mish_one_exp_wrong``, the one-exponential Mish off by its constant:
  ``test_mish_is_mish_in_training_and_on_large_inputs_when_acting``
- ``q_target_from_the_online_critic``, V and the advantages read the online critic instead of the target:
  ``test_stage2_loss_is_the_papers_equations``
- ``awr_weights_one``, AWR weights all 1: ``test_awr_weights_are_exp_advantage_over_temperature``,
  ``test_stage2_loss_is_the_papers_equations``
- ``advantage_sign_flipped``, the advantage's sign flipped: ``test_stage2_loss_is_the_papers_equations``
- ``causal_mask_removed``, the planner's causal mask removed: ``test_planner_is_causal_and_ignores_padded_tokens``
- ``kl_zero``, the KL term set to 0: ``test_kl_is_the_closed_form_gaussian_kl``,
  ``test_only_the_kl_trains_the_prior``
- ``kl_dropped_in_wiring``, the stage-1 loss drops the KL: ``test_only_the_kl_trains_the_prior``
- ``state_dropout_disabled``, state dropout disabled: ``test_state_dropout_masks_the_decoders_state``
- ``use_state_dropout_ignored``, ``use_state_dropout=false`` ignored:
  ``test_state_dropout_masks_the_decoders_state``
- ``dropped_state_reaches_the_decoder``, a dropped state still reaches the decoder:
  ``test_state_dropout_masks_the_decoders_state``
- ``polyak_reversed``, Polyak's rate reversed: ``test_polyak_moves_the_target_by_tau``,
  ``test_polyak_update_moves_target_only_in_stage2`` (test_policy.py)
- ``terminal_bootstraps``, a terminal segment that bootstraps: ``test_h_step_target_at_episode_ends``
  (test_policy.py), ``test_stage2_loss_is_the_papers_equations``
- ``timeout_not_cut``, a time-out that is not cut one step short: ``test_h_step_target_at_episode_ends``
  (test_policy.py), ``test_stage2_loss_is_the_papers_equations``
- ``bootstrap_always_gamma_h``, the bootstrap discounted by gamma^H even where the segment is cut:
  ``test_h_step_target_at_episode_ends`` (test_policy.py), ``test_stage2_loss_is_the_papers_equations``
- ``cem_returns_the_planner_mean``, CEM returns the planner mean instead of its best candidate:
  ``test_cem_returns_its_best_candidate``, ``test_acting_decodes_the_cem_latent_or_the_planner_mean``
- ``acting_ignores_cems_latent``, acting decodes the planner mean although CEM ran:
  ``test_acting_decodes_the_cem_latent_or_the_planner_mean``
- ``use_cem_ignored``, ``use_cem=false`` still runs CEM: ``test_acting_decodes_the_cem_latent_or_the_planner_mean``
- ``mixture_kl_unweighted``, a mixture planner's KL bound not weighted by the mixing weights:
  ``test_mixture_planner_head_nll_and_kl_bound_by_hand``
- ``mixture_head_logits_last``, the mixture head's mixing logits read from the end of its output:
  ``test_mixture_planner_head_nll_and_kl_bound_by_hand``
- ``mixture_cem_ignores_min_weight``, CEM may choose a component below ``planner_min_component_weight``:
  ``test_mixture_cem_searches_inside_each_component_and_skips_light_ones``,
  ``test_mixture_planner_acts_from_its_best_eligible_component``,
  ``test_mixture_cem_keeps_each_rows_components_and_states_apart``
- ``mixture_rows_mixed_up``, the components of different envs interleaved in CEM's batch:
  ``test_mixture_cem_keeps_each_rows_components_and_states_apart``
- ``mixture_cem_one_gaussian``, CEM over a mixture started from the mixture's mean in every component:
  ``test_mixture_cem_searches_inside_each_component_and_skips_light_ones``
- ``critic_ignore_decodes_the_mixture_mean``, without CEM a mixture planner decodes the mixture's mean, not its
  heaviest component's: ``test_mixture_planner_acts_from_its_best_eligible_component``
- ``cem_first_round_without_floor``, CEM's first round without the ``cem_min_std`` floor:
  ``test_cem_first_round_uses_the_std_floor``
- ``ddim_ignores_z``, DDIM decoding that ignores z: ``test_decode_is_ddim_of_the_denoiser_given_s_and_z``
- ``zforce_unmasked``, Z-force's projection not masked by ``action_is_pad``: ``test_zforce_ignores_padded_steps``
- ``zforce_cap_ignored``, ``zforce_max_norm`` not applied inside the barrier:
  ``test_zforce_cap_stops_the_barrier_above_max_norm``
- ``zforce_cap_not_passed``, the policy does not pass ``zforce_max_norm`` to the barrier:
  ``test_policy_passes_zforce_max_norm_to_the_barrier``
- ``use_zforce_ignored``, ``use_zforce=true`` adds no Z-force term:
  ``test_stage1_loss_is_diffusion_plus_kl_plus_zforce``
- ``use_zforce_false_ignored``, ``use_zforce=false`` still adds the Z-force term:
  ``test_zforce_has_gradient_wrt_decoder_and_ablation_switches_it_off`` (test_policy.py)
- ``previous_skill_is_the_cem_latent``, the planner's previous-skill token taken from the CEM latent:
  ``test_previous_skill_is_the_posterior_of_the_executed_chunk`` (test_policy.py)
- ``receding_horizon_queues_the_last_actions``, ``n_action_steps=k`` executes the last k actions of each chunk:
  ``test_receding_horizon_executes_the_first_actions_and_keeps_tokens_h_steps_apart`` (test_policy.py)
- ``receding_horizon_tokens_k_steps_apart``, with ``n_action_steps=k`` the planner's tokens are the last L
  boundaries, k steps apart, not H: the same test
- ``oldest_token_keeps_its_previous_skill``, at acting time the oldest context token still has its previous
  skill, which training never gives it: the same test
- ``receding_horizon_partial_skill_is_the_cem_latent``, a boundary fewer than H steps into the episode gets the
  previous CEM latent as its skill: the same test
- ``use_cql_ignored``, ``use_cql=false`` still adds the conservative term:
  ``test_stage2_loss_is_the_papers_equations``
- ``horizon_one_gets_two_frames_of_history``, ``horizon=1`` windows not one step per segment:
  ``test_horizon_one_plans_every_step_with_one_step_targets``
- ``rtg_token_not_the_target``, ``use_rtg=true``: the training RTG token is not the target y:
  ``test_rtg_token_is_the_target_in_training_and_v_when_acting``
- ``rtg_token_not_v_when_acting``, ``use_rtg=true``: the acting RTG token is not V(s):
  ``test_rtg_token_is_the_target_in_training_and_v_when_acting``
- ``prior_proposals_are_the_head``, mu(z)'s prior block drawn from the proposal head:
  ``test_cql_proposals_are_perturbed_data_then_prior_then_head_samples``,
  ``test_cql_proposals_draw_only_the_chosen_sources_in_their_order``
- ``proposal_noise_ignored``, mu(z)'s perturbations of z_D without their noise: the same tests
- ``proposal_sources_ignored``, mu(z) draws the prior's block whatever ``cql_proposal_sources`` says:
  ``test_cql_proposals_draw_only_the_chosen_sources_in_their_order``
- ``support_closeness_state_kernel_ignored``, the support closeness counts data latents of every state:
  ``test_support_closeness_is_one_on_data_latents_of_nearby_states_and_zero_off_them``
- ``support_closeness_counts_padding``, padded positions count as data latents: the same test
- ``support_closeness_mean_not_max``, the closeness averages over the batch's data latents: the same test
- ``support_closeness_not_in_the_soft_maximum``, the proposals on the support kept in the soft maximum:
  ``test_soft_maximum_leaves_out_the_proposals_on_the_support``
- ``hinge_keeps_the_proposals_on_the_support``, the hinges count the proposals on the support:
  ``test_hinges_leave_out_the_proposals_on_the_support``, ``test_stage2_loss_is_the_papers_equations``
- ``cql_on_support_counts_padding``, the logged share of proposals left out counts padded positions:
  ``test_stage2_loss_is_the_papers_equations``
- ``support_closeness_not_passed``, the stage-2 loss ignores ``cql_support_width``:
  ``test_stage2_loss_is_the_papers_equations``
- ``proposal_sources_not_passed``, the stage-2 loss draws every source whatever the config says:
  ``test_stage2_loss_is_the_papers_equations``
- ``cql_proposals_from_the_head_in_wiring``, the stage-2 loss passes the proposal head as the prior of mu(z):
  ``test_stage2_loss_is_the_papers_equations``
- ``expectile_unweighted``, the expectile loss ignores its padding weights:
  ``test_expectile_loss_weights_the_two_sides``,
  ``test_stage2_loss_is_the_papers_equations``
- ``awr_kl_weight_ignored``, the planner's KL to the prior at weight 1 whatever ``planner_kl_weight`` says:
  ``test_awr_planner_loss_is_weighted_nll_plus_kl``, ``test_stage2_loss_is_the_papers_equations``
- ``awr_padding_ignored``, the AWR loss averaged over padded tokens too: the same tests
- ``proposal_matching_unmasked``, the proposal head matched to the planner on padded tokens too:
  ``test_stage2_loss_is_the_papers_equations``
- ``diffusion_loss_unmasked``, Eq. 5 averaged over padded steps too:
  ``test_diffusion_loss_is_the_noise_error_over_unpadded_steps``
- ``diffusion_mask_dropped_in_wiring``, the stage-1 loss does not pass ``action_is_pad`` to Eq. 5: the same test
- ``predict_clean_roots_swapped``, the one-step prediction with sqrt(abar) and sqrt(1 - abar) swapped:
  ``test_forward_process_and_one_step_prediction_by_hand``,
  ``test_zforce_is_the_barrier_on_the_one_step_prediction_at_the_middle_step``
- ``zforce_at_the_first_step``, Z-force's prediction taken at diffusion step 0 instead of K // 2:
  ``test_zforce_is_the_barrier_on_the_one_step_prediction_at_the_middle_step``
- ``reward_scale_ignored``, the targets built from ``next.reward`` without ``reward_scale``:
  ``test_stage2_loss_is_the_papers_equations``
- ``posterior_reads_the_last_step``, a padded segment encoded from the GRU's output at step H, padding included:
  ``test_posterior_reads_the_last_real_step_of_a_padded_segment``
- ``cem_refit_unfloored``, CEM's refitted std without the ``cem_min_std`` floor:
  ``test_cem_refits_to_its_elites_with_the_std_floor``
- ``cem_refit_sample_std``, CEM's refitted std the elites' sample std (divisor n - 1) instead of their population
  std (divisor n): the same test
- ``ddim_unclipped``, DDIM's one-step prediction not clipped to [-1, 1]:
  ``test_decode_is_ddim_of_the_denoiser_given_s_and_z``, ``test_predict_action_chunk_shape_and_bounds``
  (test_policy.py)
- ``uninformative_segments_fit``, a time-out segment that starts on the last frame still fitted (weight 1):
  ``test_h_step_target_at_episode_ends`` (test_policy.py)
- ``std_floor_ignored``, the state statistics' std not floored at ``state_std_floor`` (tensor statistics):
  ``test_floor_raises_only_the_small_state_stds`` (test_processor.py)
- ``std_floor_ignored_for_array_stats``, the same for NumPy or list statistics, as LeRobot's dataset metadata
  (``meta/stats.json``) gives them: ``test_floor_raises_only_the_small_state_stds``,
  ``test_pipeline_standardizes_with_the_floored_std_and_the_checkpoint_keeps_it`` (test_processor.py)
- ``zforce_reaches_the_encoder``, Z-force's z not detached, so the barrier trains what z was computed from:
  ``test_zforce_is_the_barrier_on_the_one_step_prediction_at_the_middle_step``
- ``stage1_kl_reversed``, the stage-1 KL taken as KL(p || q): ``test_stage1_loss_feeds_eq5_and_the_kl_from_the_window``
- ``stage1_predicts_the_actions``, Eq. 5's target the clean actions instead of the noise: the same test
- ``stage1_decodes_the_posterior_mean``, stage 1 decodes the posterior's mean instead of a draw: the same test
- ``stage1_state_is_the_segment_end``, the decoder conditioned on s_t+H instead of s_t: the same test
- ``denoiser_ignores_the_step``, the denoiser's FiLM input without the diffusion step: the same test
- ``v_next_from_the_online_critic``, the bootstrap V(s_t+H) of Eq. 8 read from the online critic, not the target:
  ``test_stage2_loss_is_the_papers_equations``
- ``v_next_at_the_segment_start``, Eq. 8 bootstrapping from V(s_t) instead of V(s_t+H):
  ``test_stage2_loss_is_the_papers_equations``, ``test_horizon_one_plans_every_step_with_one_step_targets``
- ``awr_advantage_from_the_target_v``, the AWR advantage against the target critic's V instead of the online one:
  ``test_stage2_loss_is_the_papers_equations``
- ``goal_keys_swapped``, the Dict rule puts ``desired_goal`` before ``achieved_goal``: ``test_dict_observation_rule``
- ``goal_radius_045``, PointMaze's goal radius 0.45 (gymnasium-robotics') instead of maze2d's 0.5:
  ``test_goal_radius_is_half_a_cell_by_hand``
- ``collector_segments_too_long``, new goal cells up to 3 moves farther than ``--max-segment``:
  ``test_collector_frames_reward_and_segments``
- ``minari_reset_info_kept``, the Minari reset's success flag taken as the first step's:
  ``test_minari_round_trip_is_the_collected_data_frame_for_frame``
- ``minari_version_of_another_env``, with ``--env door`` another env's ``-v3`` read as AdroitHandDoor-v3's:
  ``test_minari_door_reward_convention_ignores_another_envs_version`` (test_d4rl_data.py)
- ``minari_id_without_version_reaches_minari``, a ``--minari-dataset-id`` without ``-vN`` taken as an id:
  ``test_malformed_minari_dataset_id_is_bad_input`` (test_pointmaze.py)
- ``early_close_twice_as_high``, a flawed attempt closing 10 cm above its grasp target instead of 5:
  ``test_early_close_misses_once_then_grasps`` (test_robosuite_env.py)
- ``early_close_grasps_at_the_object``, a flawed attempt's grasp moving down to the object while it closes:
  the same test
- ``early_close_retry_keeps_the_flawed_spot``, the retry's grasp held at the flawed attempt's spot: the same test
- ``early_close_not_passed``, ``--early-close`` not passed to the expert:
  ``test_collector_early_close_records_flawed_attempts`` (test_robosuite_data.py)
- ``waypoint_damping_sign``, the PD controller's damping term added: ``test_waypoint_controller_by_hand``
- ``evaluation_starts_at_the_segment_length``, evaluation starts as near the goal as the longest segment:
  ``test_umaze_distances_path_and_starts_by_hand``
- ``stitching_check_by_segment_ends``, the check measures where segments end, not how far they reach:
  ``test_stitching_check_by_hand``
- ``segment_without_its_arrival_frame``, a segment measured without the frame where it reaches its goal:
  ``test_stitching_check_by_hand``
- ``sparse_refusal_for_every_env``, the sparse-reward refusal applied to PointMaze's sparse reward too:
  ``test_gymnasium_robotics_pointmaze_spec_with_its_sparse_reward``
- ``camera_encoder_trains_in_stage2``, the camera encoder learning in stage 2 with the critics:
  ``test_camera_encoder_trains_in_stage1_and_is_frozen_in_stage2`` (test_vision.py)
- ``random_crops_when_acting``, random crops at acting time: ``test_image_encoder_crops_randomly_in_training_only``,
  ``test_camera_policy_acts_deterministically_on_the_centre_crop`` (test_vision.py)
- ``camera_encoder_in_training_mode_in_stage2``, the frozen encoder left in training mode in stage 2 (its BatchNorm
  statistics move): ``test_batch_norm_statistics_are_frozen_in_stage2`` (test_vision.py)
- ``centre_crop_rounded_up``, the centre crop's spare row put above instead of below: ``test_centre_crop_by_hand``
  (test_vision.py)
- ``random_crop_rows_and_columns_swapped``, random crops transposed:
  ``test_random_crop_takes_one_window_per_image`` (test_vision.py)
- ``resize_without_antialias``, frames resized without the antialiasing filter:
  ``test_resize_is_antialiased_bilinear_by_hand`` (test_vision.py)
- ``env_frames_subsampled_not_resized``, larger env frames subsampled instead of resized:
  ``test_resize_shape_takes_env_frames_of_another_size`` (test_vision.py)
- ``metaworld_time_outs_terminal``, MetaWorld episodes that time out marked terminal:
  ``test_collector_records_lerobot_envs_observations_and_the_noisy_expert`` (test_metaworld.py)
- ``metaworld_noise_unseeded``, MetaWorld's action noise not drawn from the episode's seed:
  ``test_collector_records_lerobot_envs_observations_and_the_noisy_expert`` (test_metaworld.py)
- ``camera_features_dropped``, the camera features zeroed in the state:
  ``test_camera_features_join_the_state_every_module_reads`` (test_vision.py)
- ``state_only_policy_changed``, a state-only policy whose initial weights are drawn differently:
  ``test_state_only_policy_trains_and_acts_as_before_cameras`` (test_vision.py)
"""

from __future__ import annotations

import math
import re
from typing import NamedTuple

import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from test_policy import A, E, S, make_batch, obs, small_config, train_steps
from torch import nn

from lerobot_gralp import modeling_gralp
from lerobot_gralp.cdae import diffusion_loss, kl_loss, zforce_loss
from lerobot_gralp.cem import cem_refine, mixture_cem_refine
from lerobot_gralp.critics import (
    PROPOSAL_SOURCES,
    LatentCritic,
    conservative_gap,
    cql_proposals,
    cql_q_loss,
    expectile_value_loss,
    polyak_update,
    support_closeness,
)
from lerobot_gralp.modeling_gralp import GralpPolicy
from lerobot_gralp.nn_utils import Mish, diag_gaussian
from lerobot_gralp.planner import awr_planner_loss, awr_weights, plan_components, plan_kl, proposal_matching_loss


def grad_of(value_fn, *leaves):
    leaves = [x.detach().clone().requires_grad_(True) for x in leaves]
    value = value_fn(*leaves)
    grads = torch.autograd.grad(value.sum(), leaves, allow_unused=True)
    return value.detach(), [torch.zeros_like(x) if g is None else g for x, g in zip(leaves, grads, strict=True)]


# ---- critics: Eq. 8-11 -------------------------------------------------------------------------
def test_conservative_gap_values_and_gradients():
    q_data, q_prop, t = torch.tensor([0.4]), torch.tensor([[1.0, 0.2, 0.3]]), 0.1
    exps = [math.exp(x / t) for x in (1.0, 0.2, 0.3, 0.4)]  # proposals, then z_D
    lse = t * math.log(sum(exps))
    p = [e / sum(exps) for e in exps]

    value, (g_data, g_prop) = grad_of(lambda d, m: conservative_gap(d, m, "mean", t), q_data, q_prop)
    assert value.item() == pytest.approx(1.5 / 3 - 0.4)
    assert g_data.item() == pytest.approx(-1.0) and g_prop[0].tolist() == pytest.approx([1 / 3] * 3)

    value, (g_data, g_prop) = grad_of(lambda d, m: conservative_gap(d, m, "logsumexp", t), q_data, q_prop)
    assert value.item() == pytest.approx(lse - 0.4)
    assert g_data.item() == pytest.approx(p[3] - 1.0)  # the push on the data latent: -(1 - p_D)
    assert g_prop[0].tolist() == pytest.approx(p[:3])

    value, (g_data, g_prop) = grad_of(lambda d, m: conservative_gap(d, m, "logsumexp_detached", t), q_data, q_prop)
    assert value.item() == pytest.approx(lse - 0.4)
    assert g_data.item() == 0.0 and g_prop[0].tolist() == pytest.approx(p[:3])

    # hinge: mean_j max(0, Q_j - Q_D); only proposals above the data latent are pushed, Q_D gets nothing
    value, (g_data, g_prop) = grad_of(lambda d, m: conservative_gap(d, m, "hinge", t), q_data, q_prop)
    assert value.item() == pytest.approx((0.6 + 0.0 + 0.0) / 3)
    assert g_data.item() == 0.0 and g_prop[0].tolist() == pytest.approx([1 / 3, 0.0, 0.0])
    with pytest.raises(ValueError, match="unknown CQL estimator"):
        conservative_gap(q_data, q_prop, "max", t)


def test_cql_q_loss_is_alpha_gap_plus_half_squared_td():
    q, y = torch.tensor([1.0, 2.0, 3.0]), torch.tensor([0.0, 0.0, 1.0])
    gap, weight = torch.tensor([0.5, 1.5, 2.0]), torch.tensor([1.0, 0.0, 1.0])
    loss, td, gap_mean = cql_q_loss(q, y, gap, alpha=2.0, weight=weight)
    assert td.item() == pytest.approx(0.5 * (1.0 + 4.0) / 2)
    assert gap_mean.item() == pytest.approx((0.5 + 2.0) / 2)
    assert loss.item() == pytest.approx(2.0 * 1.25 + 1.25)
    loss, _, gap_mean = cql_q_loss(q, y, None, alpha=2.0, weight=weight)
    assert loss.item() == pytest.approx(1.25) and gap_mean.item() == 0.0


def test_cql_proposals_are_perturbed_data_then_prior_then_head_samples():
    """mu(z) of Sec. 3.4, in its three blocks of n: z_D + noise_std * eps, samples of the state prior p(z|s),
    samples of the proposal head; no gradient reaches the data latent, the prior or the head through them.
    The prior and the head sit far apart (+-100, std 0.5 and 2), so each block shows which distribution it came
    from; with n = 4000 each block's mean is its distribution's within 0.1 and its std within 5% (per row and
    dimension: draws, not one shared offset), and noise_std = 0 gives z_D exactly."""
    torch.manual_seed(0)
    z_data = torch.tensor([[0.0, 1.0, -1.0], [10.0, 10.0, 10.0]], requires_grad=True)  # (B=2, Dz=3)
    loc = torch.ones(2, 3, requires_grad=True)
    prior = diag_gaussian(100.0 * loc, torch.full((2, 3), 0.5))
    head = diag_gaussian(-100.0 * loc, torch.full((2, 3), 2.0))
    n, noise = 4000, 0.3
    mu = cql_proposals(z_data, prior, head, n, noise)
    assert mu.shape == (2, 3 * n, 3) and not mu.requires_grad
    blocks = ((mu[:, :n], z_data.detach(), noise), (mu[:, n:2 * n], torch.full((2, 3), 100.0), 0.5),
              (mu[:, 2 * n:], torch.full((2, 3), -100.0), 2.0))
    for block, mean, std in blocks:
        torch.testing.assert_close(block.mean(dim=1), mean, atol=0.1, rtol=0)
        torch.testing.assert_close(block.std(dim=1), torch.full((2, 3), std), atol=0, rtol=0.05)
    eps = (mu[:, :n] - z_data.detach().unsqueeze(1)) / noise
    assert (eps[0] - eps[1]).abs().mean() > 0.5  # each row draws its own perturbations
    exact = cql_proposals(z_data, prior, head, 2, 0.0)[:, :2]
    assert torch.equal(exact, z_data.detach().unsqueeze(1).expand(-1, 2, -1))


def test_cql_proposals_draw_only_the_chosen_sources_in_their_order():
    """``cql_proposal_sources`` picks the blocks of mu(z): the prior (at +100) and the head (at -100) show which
    block came from where, and each block is the same draw as with every source (perturbations first, then the
    prior, then the head, from one random stream: the default draws exactly what it drew before the option)."""
    z_data = torch.zeros(2, 3)
    prior = diag_gaussian(torch.full((2, 3), 100.0), torch.full((2, 3), 0.5))
    head = diag_gaussian(torch.full((2, 3), -100.0), torch.full((2, 3), 2.0))

    def draw(sources):
        torch.manual_seed(0)
        return cql_proposals(z_data, prior, head, 5, 0.3, sources)

    every = draw(("perturbed", "prior", "head"))
    torch.manual_seed(0)
    assert torch.equal(every, cql_proposals(z_data, prior, head, 5, 0.3))  # the default: all three
    torch.manual_seed(0)
    torch.testing.assert_close(every[:, :5], 0.3 * torch.randn(2, 5, 3))  # z_D = 0: the noise itself
    assert torch.equal(draw(("perturbed",)), every[:, :5])
    local_head = draw(("perturbed", "head"))
    assert local_head.shape == (2, 10, 3) and torch.equal(local_head[:, :5], every[:, :5])
    assert (local_head[:, 5:] < -90).all()  # the head's block, no prior sample among them
    prior_only = draw(("prior",))
    assert prior_only.shape == (2, 5, 3) and (prior_only > 90).all()


def test_support_closeness_is_one_on_data_latents_of_nearby_states_and_zero_off_them():
    """d_ij = max_b k_s(s_i, s_b) k_z(z_ij, z_b), worked out by hand: two samples with data latents 0 and 1
    (Dz = 1), proposals at 0, 0.5, 1 and 5, latent width 0.1, state width 1. At one shared state every proposal on
    either data latent is on the support (d = 1) and those between or beyond are not (exp(-0.5^2 / 0.02) =
    exp(-12.5)); with the states 10 apart only the sample's own data latent counts (exp(-100 / 2) ~ 0 for the
    other's); padding is no data."""
    z = torch.tensor([[[0.0]], [[1.0]]])  # (B=2, L=1, Dz=1)
    mu = torch.tensor([0.0, 0.5, 1.0, 5.0]).view(1, 1, 4, 1).expand(2, 1, 4, 1)
    valid = torch.ones(2, 1)
    same = support_closeness(mu, z, torch.zeros(2, 1, 3), valid, latent_width=0.1, state_width=1.0)
    exact = {"atol": 0.0, "rtol": 1e-4}  # exp(-12.5) = 3.7e-6 and exp(-50) are checked, not lost in an atol
    torch.testing.assert_close(same, torch.tensor([1.0, math.exp(-12.5), 1.0, 0.0]).expand(2, 1, 4), **exact)
    apart = support_closeness(mu, z, torch.tensor([[[0.0, 0, 0]], [[10.0, 0, 0]]]), valid, 0.1, 1.0)
    torch.testing.assert_close(apart[0, 0], torch.tensor([1.0, math.exp(-12.5), math.exp(-50.0), 0.0]), **exact)
    torch.testing.assert_close(apart[1, 0], torch.tensor([math.exp(-50.0), math.exp(-12.5), 1.0, 0.0]), **exact)
    padded = support_closeness(mu, z, torch.zeros(2, 1, 3), torch.tensor([[1.0], [0.0]]), 0.1, 1.0)
    # data latent 1 is padding: the proposal on it is only exp(-50) close to latent 0
    torch.testing.assert_close(padded[1, 0], torch.tensor([1.0, math.exp(-12.5), math.exp(-50.0), 0.0]), **exact)
    # the kernel's width: a proposal 0.1 from a data latent at the same state is exp(-1/2) on the support
    torch.testing.assert_close(support_closeness(torch.full((1, 1, 1, 1), 0.1), z[:1], torch.zeros(1, 1, 3),
                                                valid[:1], 0.1, 1.0), torch.full((1, 1, 1), math.exp(-0.5)))


def test_soft_maximum_leaves_out_the_proposals_on_the_support():
    """``on_support`` proposals drop out of the soft maximum: T log(sum_{j off} e^(Q_j / T) + e^(Q_D / T)) - Q_D.
    At the default T = 0.02, Q_D = 0 and Q_mu = (0.66, 0.1), a best-mode proposal 0.66 above a worst-mode data
    latent: with the first left out the gap is 0.02 log(e^5 + 1) = 0.100135, with none left out
    0.02 log(e^33 + e^5 + 1) = 0.66000 (the proposal on the support would dominate it), with both left out 0 (z_D
    alone). The proposal left out gets no gradient; the other its softmax weight e^5 / (e^5 + 1)."""
    q_data, q_mu = torch.zeros(1, dtype=torch.float64), torch.tensor([[0.66, 0.1]], dtype=torch.float64)
    gap = lambda out: conservative_gap(q_data, q_mu, "logsumexp", 0.02, on_support=out).item()  # noqa: E731
    assert gap(torch.tensor([[True, False]])) == pytest.approx(0.02 * math.log(math.exp(5) + 1), abs=1e-9)
    assert gap(torch.tensor([[False, False]])) == pytest.approx(0.02 * math.log(math.exp(33) + math.exp(5) + 1),
                                                                abs=1e-9)
    assert gap(None) == gap(torch.tensor([[False, False]]))
    assert gap(torch.tensor([[True, True]])) == 0.0
    q = q_mu.clone().requires_grad_(True)
    left_out = conservative_gap(q_data, q, "logsumexp", 0.02, on_support=torch.tensor([[True, False]]))
    (grad,) = torch.autograd.grad(left_out.sum(), q)
    assert grad[0, 0].item() == 0.0
    assert grad[0, 1].item() == pytest.approx(math.exp(5) / (math.exp(5) + 1), abs=1e-9)
    with pytest.raises(ValueError, match="proposals on the support are left out by"):
        conservative_gap(q_data, q_mu, "mean", 0.02, on_support=torch.tensor([[True, False]]))


def test_hinges_leave_out_the_proposals_on_the_support():
    """A hinge term of a proposal on the support is 0, still counted in the mean over the M proposals. Q_D = 0,
    Q_mu = (0.66, 0.1): the hinge is (0.66 + 0.1) / 2 = 0.38 with none left out and 0.1 / 2 = 0.05 with the first
    left out; against V(s) = 0.2 (``"hinge_value"``) (0.46 + 0) / 2 = 0.23 and 0. The proposal left out gets no
    gradient, the other 1 / M = 1/2 where it lies above the reference."""
    q_data, q_mu = torch.zeros(1, dtype=torch.float64), torch.tensor([[0.66, 0.1]], dtype=torch.float64)
    v = torch.full((1,), 0.2, dtype=torch.float64)
    first = torch.tensor([[True, False]])
    gap = lambda est, out: conservative_gap(q_data, q_mu, est, 0.02, v, on_support=out).item()  # noqa: E731
    assert gap("hinge", None) == pytest.approx(0.38, abs=1e-12)
    assert gap("hinge", torch.tensor([[False, False]])) == pytest.approx(0.38, abs=1e-12)
    assert gap("hinge", first) == pytest.approx(0.05, abs=1e-12)
    assert gap("hinge_value", None) == pytest.approx(0.23, abs=1e-12)
    assert gap("hinge_value", first) == 0.0
    q = q_mu.clone().requires_grad_(True)
    (grad,) = torch.autograd.grad(conservative_gap(q_data, q, "hinge", 0.02, on_support=first).sum(), q)
    assert grad.tolist() == [[0.0, 0.5]]


def test_soft_maximum_cql_ties_the_better_in_support_modes_of_one_state():
    """The fixed point docs/method.md states ("Known limit: several modes of different value at one state").

    One state whose data show modes k with shares p_k and returns r_k (one step: y = r_k), the proposals covering
    every mode (the prior's samples do), a table Q_k. The expected loss sum_k p_k [alpha gap_k + (Q_k - r_k)^2 / 2]
    is convex; as T -> 0 the gap is max_j Q_j - Q_k, so every mode below the maximum settles at r_k + alpha and
    the maximum at r_best - alpha (1 - p_best) / p_best. Where that falls below the next mode, the modes S at the
    top (those with r_k + alpha >= c) tie at c = sum_S p_k r_k / sum_S p + alpha (1 - 1 / sum_S p): with six equal
    shares, r = 0.2 .. 1.0 in steps of 0.16 and alpha 0.3, S is the top five (mean 0.68) and c = 0.68 + 0.3 (1 - 6/5)
    = 0.62, the lowest mode 0.2 + 0.3 = 0.5 < 0.62.
    Two modes p = (1/2, 1/2), r = (1, 0), alpha 0.1 keep their order: 1 - 0.1 = 0.9 and 0 + 0.1.
    """
    def fixed_point(r, p, alpha, t):
        r, p = torch.tensor(r, dtype=torch.float64), torch.tensor(p, dtype=torch.float64)
        q = r.clone().requires_grad_(True)
        opt = torch.optim.LBFGS([q], max_iter=500, tolerance_grad=1e-12, tolerance_change=1e-14,
                                line_search_fn="strong_wolfe")

        def closure():
            opt.zero_grad()
            gap = conservative_gap(q, q.expand(len(r), -1), "logsumexp", t)  # sample k: z_D = mode k
            loss = cql_q_loss(q, r, gap, alpha, weight=p)[0]
            loss.backward()
            return loss

        for _ in range(20):
            opt.step(closure)
        return q.detach().tolist()

    rewards = [0.2, 0.36, 0.52, 0.68, 0.84, 1.0]
    assert fixed_point(rewards, [1 / 6] * 6, 0.3, 1e-4) == pytest.approx([0.5] + [0.62] * 5, abs=1e-3)
    # unequal shares: S = the top three, c = (0.2 * 0.5 + 0.3 * 0.6 + 0.4 * 0.7) / 0.9 + 0.3 (1 - 1 / 0.9) = 0.5889
    assert fixed_point([0.0, 0.5, 0.6, 0.7], [0.1, 0.2, 0.3, 0.4], 0.3, 1e-4) == pytest.approx(
        [0.3] + [0.5889] * 3, abs=1e-3)
    assert fixed_point([1.0, 0.0], [0.5, 0.5], 0.1, 1e-4) == pytest.approx([0.9, 0.1], abs=1e-3)


def test_soft_maximum_cql_keeps_the_modes_apart_when_proposals_stay_local():
    """The table of the test above with each sample's proposals off the support beside its own mode only (what
    ``cql_proposal_sources=("perturbed",)`` aims at: no proposal on another mode), one entry Q_off_k per mode
    with no data and so no TD term: the gap T log(e^(Q_off_k / T) + e^(Q_k / T)) - Q_k pushes Q_off_k down until
    it is a few T below Q_k, and Q_k up by alpha (1 - p_D), which fades with it, so each mode settles at its own
    return and the order survives; the same six modes tie at 0.62 when the proposals cover every mode."""
    r = torch.tensor([0.2, 0.36, 0.52, 0.68, 0.84, 1.0], dtype=torch.float64)
    p = torch.full((6,), 1 / 6, dtype=torch.float64)
    q = r.clone().requires_grad_(True)
    off = r.clone().requires_grad_(True)  # the proposals start level with the data
    opt = torch.optim.Adam([q, off], lr=0.01)
    for _ in range(3000):
        opt.zero_grad()
        gap = conservative_gap(q, off.unsqueeze(-1), "logsumexp", 0.02)
        cql_q_loss(q, r, gap, 0.3, weight=p)[0].backward()
        opt.step()
    assert q.detach().tolist() == pytest.approx(r.tolist(), abs=0.01)
    assert (off < q - 0.05).all()


def test_mean_and_hinge_cql_fixed_points_on_one_state():
    """The table of the soft-maximum test above, for the literal mean of Eq. 10 and for the hinge: with equally
    common modes both keep the returns' order, where the soft maximum ties them (docs/method.md, "Known limit:
    several modes"); with a rare best mode the mean puts it last.

    Sample k (share p_k) has z_D = mode k and one proposal in each of the other K - 1 modes (one in its own mode
    would tie with z_D exactly, which continuous samples never do). Setting the update of Q_m to 0:
    * ``"mean"``: p_m (Q_m - r_m) - alpha p_m + alpha (1 - p_m) / (K - 1) = 0, so
      Q_m = r_m + alpha (1 - (1 - p_m) / ((K - 1) p_m)): the modes stay at their returns when the data show them
      equally often, and a rarer mode moves down by its deficit. r = (0, 0.5, 0.6, 0.7), p = (0.1, 0.2, 0.3, 0.4),
      alpha 0.3: (1 - p) / (3 p) = (3, 4/3, 7/9, 1/2), so Q = (-0.6, 0.4, 0.6667, 0.85); the shares reversed,
      (1 - p) / (3 p) = (1/2, 7/9, 4/3, 3) and Q = (0.15, 0.5667, 0.5, 0.1): the best mode last.
    * ``"hinge"`` (Q(s, z_D) detached): a proposal in mode m is pushed by alpha / (K - 1) for each sample whose
      own mode scores lower, so p_m (Q_m - r_m) + alpha sum_{k: Q_k < Q_m} p_k / (K - 1) = 0. Six equal shares,
      alpha 0.3: Q_m = r_m - 0.06 (number of lower modes) = (0.2, 0.3, 0.4, 0.5, 0.6, 0.7) for r = 0.2 .. 1.0.
    The hinge's update is no gradient of one loss (the reference is detached), so the fixed point is found by
    iterating the update the optimiser applies, preconditioned by the shares.
    """
    def fixed_point(r, p, alpha, estimator):
        r, p = torch.tensor(r, dtype=torch.float64), torch.tensor(p, dtype=torch.float64)
        others = torch.tensor([[j for j in range(len(r)) if j != k] for k in range(len(r))])
        q = r.clone().requires_grad_(True)
        for _ in range(2000):
            gap = conservative_gap(q, q[others], estimator, temperature=1.0)
            (grad,) = torch.autograd.grad(cql_q_loss(q, r, gap, alpha, weight=p)[0], q)
            with torch.no_grad():
                q -= 0.5 * grad * p.sum() / p
        return q.detach().tolist()

    assert fixed_point([0.0, 0.5, 0.6, 0.7], [0.1, 0.2, 0.3, 0.4], 0.3, "mean") == pytest.approx(
        [-0.6, 0.4, 0.6 + 0.2 / 3, 0.85], abs=1e-6)
    assert fixed_point([0.0, 0.5, 0.6, 0.7], [0.4, 0.3, 0.2, 0.1], 0.3, "mean") == pytest.approx(
        [0.15, 0.5 + 0.2 / 3, 0.5, 0.1], abs=1e-6)
    rewards = [0.2, 0.36, 0.52, 0.68, 0.84, 1.0]
    assert fixed_point(rewards, [1 / 6] * 6, 0.3, "mean") == pytest.approx(rewards, abs=1e-6)
    assert fixed_point(rewards, [1 / 6] * 6, 0.3, "hinge") == pytest.approx([0.2, 0.3, 0.4, 0.5, 0.6, 0.7], abs=1e-6)


def test_expectile_loss_weights_the_two_sides():
    v, q = torch.zeros(3), torch.tensor([1.0, -2.0, 5.0])
    loss = expectile_value_loss(v, q, expectile=0.7, weight=torch.tensor([1.0, 1.0, 0.0]))
    assert loss.item() == pytest.approx((0.7 * 1.0 + 0.3 * 4.0) / 2)  # MSE would give 2.5


def test_q_min_is_the_elementwise_minimum():
    critic = LatentCritic(state_dim=2, latent_dim=1, hidden_dim=4, num_layers=3)
    critic.q = lambda s, z: (torch.tensor([1.0, 5.0]), torch.tensor([3.0, 2.0]))
    assert critic.q_min(torch.zeros(2, 2), torch.zeros(2, 1)).tolist() == [1.0, 2.0]


def test_cem_scores_each_candidate_by_q_min_of_its_state():
    torch.manual_seed(0)
    critic = LatentCritic(state_dim=3, latent_dim=2, hidden_dim=8, num_layers=3)
    state, z = torch.randn(4, 3), torch.randn(4, 5, 2)
    q1, q2 = critic.q(state.unsqueeze(1).expand(-1, 5, -1), z)
    assert (q1 - q2).abs().min() > 1e-4  # the two heads differ, so min vs max shows
    torch.testing.assert_close(critic.q_min_candidates(state, z), torch.minimum(q1, q2), rtol=1e-5, atol=1e-6)


def test_mish_is_mish_in_training_and_on_large_inputs_when_acting():
    x = torch.cat([torch.linspace(-100.0, 100.0, 5001), torch.randn(5000) * 3])  # above Mish.MIN_NUMEL
    mish = Mish()
    assert torch.equal(mish.train()(x), F.mish(x))  # training: PyTorch's kernel, bit for bit
    assert torch.equal(mish.eval()(x), F.mish(x))  # with autograd on (a gradient is wanted): the kernel too
    with torch.no_grad():  # acting: the one-exponential form on large inputs, the kernel on small ones
        one_exp = mish.eval()(x)
        assert not torch.equal(one_exp, F.mish(x))  # the other formula did run
        torch.testing.assert_close(one_exp, F.mish(x), rtol=1e-5, atol=1e-6)
        assert torch.equal(mish.eval()(x[:10]), F.mish(x[:10]))


def test_critic_paths_have_critic_layers_linear_layers_and_share_the_first():
    critic = LatentCritic(state_dim=3, latent_dim=2, hidden_dim=8, num_layers=3)
    linears = {name: sum(isinstance(m, nn.Linear) for m in module.modules())
               for name, module in (("trunk", critic.trunk), ("q1", critic.q1), ("q2", critic.q2),
                                    ("v", critic.v_head))}
    assert linears == {"trunk": 1, "q1": 2, "q2": 2, "v": 2}  # 3 linear layers from s to each output


def test_polyak_moves_the_target_by_tau():
    target, online = nn.Linear(2, 1), nn.Linear(2, 1)
    t0, o0 = [p.detach().clone() for p in target.parameters()], [p.detach().clone() for p in online.parameters()]
    polyak_update(target, online, tau=0.1)
    for t_new, t_old, o in zip(target.parameters(), t0, o0, strict=True):
        torch.testing.assert_close(t_new, 0.9 * t_old + 0.1 * o)
    for o_new, o in zip(online.parameters(), o0, strict=True):
        torch.testing.assert_close(o_new, o)


# ---- planner: Eq. 11-12 ------------------------------------------------------------------------
def test_awr_weights_are_exp_advantage_over_temperature():
    w = awr_weights(torch.tensor([0.0, 0.3, -0.3, 10.0]), temperature=0.3, clip=100.0)
    assert w.tolist() == pytest.approx([1.0, math.e, 1 / math.e, 100.0])


def test_awr_planner_loss_is_weighted_nll_plus_kl():
    plan = diag_gaussian(torch.zeros(2, 1), torch.ones(2, 1))
    behaviour = diag_gaussian(torch.ones(2, 1), torch.ones(2, 1))
    z = torch.tensor([[1.0], [0.0]])
    loss, kl = awr_planner_loss(plan, z, torch.tensor([2.0, 3.0]), behaviour, kl_weight=0.5,
                                valid=torch.tensor([True, False]))
    nll = 0.5 * math.log(2 * math.pi) + 0.5  # -log N(1; 0, 1)
    assert kl.item() == pytest.approx(0.5)  # KL(N(0, 1) || N(1, 1))
    assert loss.item() == pytest.approx(2.0 * nll + 0.5 * 0.5)


def test_planner_is_causal_and_ignores_padded_tokens():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(planner_context=4, planner_dropout=0.0)).eval()
    planner, dz = policy.planner, policy.config.latent_dim
    states, prev = torch.randn(2, 4, S + E), torch.randn(2, 4, dz)
    has_prev, pad = torch.ones(2, 4, dtype=torch.bool), torch.zeros(2, 4, dtype=torch.bool)
    base = planner(states, prev, has_prev, pad).mean
    later = states.clone()
    later[:, 2:] += 5.0  # change the future tokens
    out = planner(later, prev, has_prev, pad).mean
    torch.testing.assert_close(out[:, :2], base[:, :2])
    assert (out[:, 2:] - base[:, 2:]).abs().max() > 1e-3
    # a padded token is seen by nobody else
    pad[:, 1] = True
    changed = states.clone()
    changed[:, 1] += 5.0
    a, b = planner(states, prev, has_prev, pad).mean, planner(changed, prev, has_prev, pad).mean
    torch.testing.assert_close(a[:, [0, 2, 3]], b[:, [0, 2, 3]])


# ---- the stage 2 loss, wired: Eq. 8-12 by hand -------------------------------------------------
class _ReferenceWindow(NamedTuple):
    """A batch's window cut into its L segments by hand."""

    s: torch.Tensor  # (B, L, S) chunk-boundary states s_t
    s_next: torch.Tensor  # (B, L, S) s_t+H
    valid: torch.Tensor  # (B, L) segments that start inside the episode
    seg_s: torch.Tensor  # (B, L, H, S) each segment's states, actions and action padding
    seg_a: torch.Tensor
    seg_pad: torch.Tensor


def _reference_window(policy: GralpPolicy, batch: dict) -> _ReferenceWindow:
    c = policy.config
    h, length = c.horizon, c.planner_context
    states = torch.cat([batch["observation.state"], batch["observation.environment_state"]], -1)
    b = states.shape[0]
    s_all = states[:, ::h]  # chunk-boundary states, (B, L + 1, S)
    return _ReferenceWindow(s_all[:, :-1], s_all[:, 1:], ~batch["observation.state_is_pad"][:, ::h][:, :-1],
                            states[:, :-1].reshape(b, length, h, -1), batch["action"].reshape(b, length, h, -1),
                            batch["action_is_pad"].reshape(b, length, h))


def _reference_latents(policy: GralpPolicy, w: _ReferenceWindow) -> torch.Tensor:
    """The posterior means of the window's segments, (B, L, Dz)."""
    with torch.no_grad():
        z = policy.cdae.posterior(w.seg_s.flatten(0, 1), w.seg_a.flatten(0, 1), w.seg_pad.flatten(0, 1)).mean
    return z.view(*w.valid.shape, -1)


def _gaussian_kl_by_hand(m1, s1, m2, s2):
    """KL(N(m1, s1^2) || N(m2, s2^2)) of diagonal Gaussians, summed over the last dim."""
    return (torch.log(s2 / s1) + (s1 ** 2 + (m1 - m2) ** 2) / (2 * s2 ** 2) - 0.5).sum(-1)


def _reference_support_closeness(policy: GralpPolicy, s, z, valid, mu) -> torch.Tensor:
    """d of each proposal (B, L, M): max over the batch's valid data latents b of
    exp(-|s - s_b|^2 / (2 sigma_s^2)) exp(-|mu_j - z_b|^2 / (2 sigma_z^2)); 0 without the support test."""
    c = policy.config
    if c.cql_support_width is None:
        return torch.zeros(mu.shape[:-1])
    near = torch.exp(-((s[:, :, None, None] - s[None, None]) ** 2).sum(-1) / (2 * c.cql_support_state_width**2))
    on = torch.exp(-((mu[:, :, :, None, None] - z[None, None, None]) ** 2).sum(-1) / (2 * c.cql_support_width**2))
    return (near[:, :, None] * valid.float()[None, None, None] * on).flatten(-2).amax(-1)


def _reference_stage2_loss(policy: GralpPolicy, batch: dict, mu: torch.Tensor) -> torch.Tensor:
    """Algorithm 1 lines 13-16 written out from the paper's equations, independently of the policy's code."""
    c = policy.config
    h, length = c.horizon, c.planner_context
    b = batch["action"].shape[0]
    pad = batch["observation.state_is_pad"]
    window = _reference_window(policy, batch)
    s, s_next, valid, z = window.s, window.s_next, window.valid, _reference_latents(policy, window)
    with torch.no_grad():
        prior = policy.cdae.prior(s)
        target = policy.critic_target
        v_next = target.v(s_next)
        q_t = torch.minimum(*target.q(s, z))
    # Eq. 8 by hand, with the episode-end rules
    rewards = batch["next.reward"].reshape(b, length, h) * c.reward_scale
    r_pad = batch["next.reward_is_pad"].reshape(b, length, h)
    y = torch.zeros(b, length)
    fit = torch.zeros(b, length)
    for i in range(b):
        for j in range(length):
            n = int((~r_pad[i, j]).sum())
            ended = j == length - 1 and bool(pad[i, -1])
            if ended and c.episode_end == "timeout":
                n -= 1  # cut one step short, bootstrap from the last recorded state
            bootstrap = 0.0 if (ended and c.episode_end == "terminal") else c.discount ** n * float(v_next[i, j])
            y[i, j] = sum(c.discount ** k * float(rewards[i, j, k]) for k in range(n)) + bootstrap
            fit[i, j] = float(valid[i, j]) * float(n > 0)
    vmask = valid.float()
    # expectile V (Eq. 11, Algorithm 1 l. 14)
    v = policy.critic.v(s)
    u, v_weight = (q_t - v, vmask) if c.value_target == "q" else (y - v, fit)
    l_v = (torch.where(u > 0, c.expectile, 1 - c.expectile) * u ** 2 * v_weight).sum() / v_weight.sum()
    # TD + CQL per Q_i (Eq. 10)
    q1, q2 = policy.critic.q(s, z)
    q1_mu, q2_mu = policy.critic.q(s.unsqueeze(2).expand(-1, -1, mu.shape[2], -1), mu)
    l_q = 0.0
    for q, q_mu in ((q1, q1_mu), (q2, q2_mu)):
        l_q = l_q + 0.5 * ((q - y) ** 2 * fit).sum() / fit.sum()
        if c.use_cql:
            kept = (_reference_support_closeness(policy, s, z, valid, mu) <= 0.5).float()  # d > 1/2: left out
            if c.cql_estimator == "hinge":
                gap = (kept * torch.relu(q_mu - q.detach().unsqueeze(-1))).mean(-1)
            elif c.cql_estimator == "hinge_value":
                gap = (kept * torch.relu(q_mu - target.v(s).unsqueeze(-1))).mean(-1)
            elif c.cql_estimator == "mean":
                gap = q_mu.mean(-1) - q
            else:
                data = q if c.cql_estimator == "logsumexp" else q.detach()
                t = c.cql_temperature
                gap = t * torch.log((kept * torch.exp(q_mu / t)).sum(-1) + torch.exp(data / t)) - data
            l_q = l_q + c.cql_alpha * (gap * fit).sum() / fit.sum()
    # AWR planner (Eq. 11-12) with KL to the prior; the proposal head follows the planner
    prev = torch.cat([torch.zeros_like(z[:, :1]), z[:, :-1]], 1)
    has_prev = torch.cat([torch.zeros_like(valid[:, :1]), valid[:, :-1]], 1)
    plan = policy.planner(s, prev, has_prev, ~valid)
    weights = torch.exp((q_t - v.detach()) / c.awr_temperature).clamp(max=c.awr_weight_clip)
    m, sd = plan.mean, plan.stddev
    nll = (0.5 * ((z - m) / sd) ** 2 + sd.log() + 0.5 * math.log(2 * math.pi)).sum(-1)
    kl = _gaussian_kl_by_hand
    l_pi = ((weights * nll + c.planner_kl_weight * kl(m, sd, prior.mean, prior.stddev)) * vmask).sum() / vmask.sum()
    head = policy.proposal(s)
    l_prop = (kl(m.detach(), sd.detach(), head.mean, head.stddev) * vmask).sum() / vmask.sum()
    return l_v + l_q + l_pi + l_prop


@pytest.mark.parametrize(("estimator", "use_cql", "episode_end", "value_target", "sources", "support"), [
    ("hinge", True, "terminal", "q", PROPOSAL_SOURCES, None), ("hinge", True, "timeout", "y", PROPOSAL_SOURCES, None),
    ("logsumexp", True, "terminal", "q", PROPOSAL_SOURCES, None),
    ("logsumexp_detached", True, "timeout", "q", ("head",), None),
    ("mean", True, "terminal", "y", PROPOSAL_SOURCES, None), ("hinge", False, "terminal", "q", PROPOSAL_SOURCES, None),
    ("hinge_value", True, "timeout", "y", PROPOSAL_SOURCES, None),
    ("logsumexp", True, "timeout", "y", ("perturbed",), None),
    ("logsumexp", True, "terminal", "q", PROPOSAL_SOURCES, (1.0, 2.0)),
    ("logsumexp_detached", True, "timeout", "y", PROPOSAL_SOURCES, (0.7, 3.0)),
    ("hinge_value", True, "terminal", "q", PROPOSAL_SOURCES, (1.0, 2.0)),
    ("hinge", True, "timeout", "y", PROPOSAL_SOURCES, (0.7, 3.0)),
])
def test_stage2_loss_is_the_papers_equations(monkeypatch, estimator, use_cql, episode_end, value_target, sources,
                                             support):
    torch.manual_seed(0)
    width, state_width = support or (None, 0.1)
    cfg = small_config(stage1_steps=0, planner_dropout=0.0, cql_estimator=estimator, use_cql=use_cql,
                       episode_end=episode_end, cql_alpha=0.7, expectile=0.8, awr_temperature=0.5,
                       value_target=value_target, reward_scale=2.5, cql_proposal_sources=sources,
                       cql_support_width=width, cql_support_state_width=state_width)
    policy = GralpPolicy(cfg)
    with torch.no_grad():  # a target critic that differs from the online one
        for p in policy.critic_target.parameters():
            p.add_(0.1 * torch.randn_like(p))
    batch = make_batch(cfg, b=6, seed=3)
    z_shape = (6, cfg.planner_context, 2 * cfg.cql_num_samples, cfg.latent_dim)
    mu = torch.randn(z_shape, generator=torch.Generator().manual_seed(1))
    calls = []

    def fixed_proposals(*args):  # fixed proposals for both sides; the arguments are checked below
        calls.append(args)
        return mu

    monkeypatch.setattr(modeling_gralp, "cql_proposals", fixed_proposals)
    policy.train()
    loss, info = policy.forward(batch)
    expected = _reference_stage2_loss(policy, batch, mu)
    if use_cql:  # mu(z) is drawn around the posterior latents, from the state prior and from the proposal head
        (z_d, prior, head, n, noise_std, drawn_sources), = calls
        window = _reference_window(policy, batch)
        s = window.s
        torch.testing.assert_close(z_d, _reference_latents(policy, window))
        torch.testing.assert_close(prior.mean, policy.cdae.prior(s).mean)
        torch.testing.assert_close(head.mean, policy.proposal(s).mean)
        assert (n, noise_std, drawn_sources) == (cfg.cql_num_samples, cfg.cql_noise_std, sources)
        if support is not None:  # some proposals are left out and some are not
            on = _reference_support_closeness(policy, s, z_d, window.valid, mu)
            assert on.min() < 0.2 and on.max() > 0.8, (on.min(), on.max())
            assert info["cql_on_support"] == pytest.approx((on > 0.5)[window.valid].float().mean().item())
        else:
            assert "cql_on_support" not in info
    else:
        assert calls == []
    torch.testing.assert_close(loss, expected, rtol=1e-5, atol=1e-6)
    # the same gradients on the critic: nothing detached or attached where the equations do not say so
    got = torch.autograd.grad(loss, list(policy.critic.parameters()), allow_unused=True)
    want = torch.autograd.grad(expected, list(policy.critic.parameters()), allow_unused=True)
    for g, w in zip(got, want, strict=True):
        torch.testing.assert_close(g, w, rtol=1e-4, atol=1e-6)
    assert (info["cql_gap"] != 0.0) is use_cql


def test_posterior_reads_the_last_real_step_of_a_padded_segment():
    """A segment that ends n < H steps in is encoded from its n real steps: the same Gaussian as the GRU run on
    those steps alone, whatever the padded steps hold."""
    torch.manual_seed(0)
    posterior = GralpPolicy(small_config()).cdae.posterior
    h = 4
    states, actions = torch.randn(2, h, S + E), torch.randn(2, h, A)
    pad = torch.tensor([[False, False, True, True], [False] * h])
    full = posterior(states, actions, pad)
    prefix = posterior(states[:1, :2], actions[:1, :2])
    torch.testing.assert_close(full.mean[:1], prefix.mean)
    torch.testing.assert_close(full.stddev[:1], prefix.stddev)
    other_states, other_actions = states.clone(), actions.clone()
    other_states[0, 2:], other_actions[0, 2:] = 5.0, -5.0
    torch.testing.assert_close(posterior(other_states, other_actions, pad).mean, full.mean)
    torch.testing.assert_close(full.mean[1:], posterior(states[1:], actions[1:]).mean)  # unpadded: all H steps


# ---- stage 1: Eq. 5-7 --------------------------------------------------------------------------
def test_kl_is_the_closed_form_gaussian_kl():
    q = diag_gaussian(torch.tensor([[1.0, 0.0]]), torch.tensor([[0.5, 1.0]]))
    p = diag_gaussian(torch.tensor([[0.0, 0.0]]), torch.tensor([[1.0, 2.0]]))
    by_hand = (math.log(1 / 0.5) + (0.25 + 1.0) / 2 - 0.5) + (math.log(2.0) + 1.0 / 8 - 0.5)
    assert kl_loss(q, p).item() == pytest.approx(by_hand)


def test_only_the_kl_trains_the_prior():
    for beta, expect_grad in ((0.005, True), (0.0, False)):
        torch.manual_seed(0)
        policy = GralpPolicy(small_config(beta_kl=beta)).train()
        loss, _ = policy.forward(make_batch(policy.config))
        loss.backward()
        prior_grad = sum(float(p.grad.abs().sum()) for p in policy.cdae.prior.parameters() if p.grad is not None)
        assert (prior_grad > 0) is expect_grad


def test_stage1_loss_is_diffusion_plus_kl_plus_zforce():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(zforce_weight=0.3, beta_kl=0.2)).train()
    _, info = policy.forward(make_batch(policy.config))
    assert info["zforce_loss"] != 0.0
    assert info["stage1_loss"] == pytest.approx(info["diffusion_loss"] + 0.2 * info["kl"] + 0.3 * info["zforce_loss"],
                                                rel=1e-5)


def _cosine_abar_by_hand(k_train: int) -> list[float]:
    """abar_k of the "squaredcos_cap_v2" schedule (Nichol & Dhariwal 2021): beta_i = min(1 - f(i + 1) / f(i), 0.999),
    f(t) = cos((t / K + 0.008) / 1.008 * pi / 2)^2, abar_k = prod_{i <= k} (1 - beta_i)."""
    def f(t):
        return math.cos((t / k_train + 0.008) / 1.008 * math.pi / 2) ** 2
    abar, prod = [], 1.0
    for i in range(k_train):
        prod *= 1.0 - min(1.0 - f(i + 1) / f(i), 0.999)
        abar.append(prod)
    return abar


def test_diffusion_loss_is_the_noise_error_over_unpadded_steps(monkeypatch):
    """Eq. 5 on two (3, 2) chunks, the first with its last step padded, the second with its last two: per step
    the mean over action dims of the squared error (the paper's squared norm divided by A), averaged over the
    batch's three real steps (not per chunk first); without a mask, over all six. The stage-1 loss passes the
    window's ``action_is_pad`` of each segment."""
    eps = torch.zeros(2, 3, 2)
    eps_pred = torch.tensor([[[1.0, 3.0], [2.0, 0.0], [10.0, 10.0]], [[4.0, 0.0], [7.0, 7.0], [7.0, 7.0]]])
    pad = torch.tensor([[False, False, True], [False, True, True]])
    assert diffusion_loss(eps_pred, eps, pad).item() == pytest.approx((5 + 2 + 8) / 3)
    assert diffusion_loss(eps_pred, eps, None).item() == pytest.approx((5 + 2 + 100 + 8 + 49 + 49) / 6)
    seen = []
    monkeypatch.setattr(modeling_gralp, "diffusion_loss", lambda p, e, m: seen.append(m) or diffusion_loss(p, e, m))
    policy = GralpPolicy(small_config()).train()
    batch = make_batch(policy.config)
    policy.forward(batch)
    window = _reference_window(policy, batch)
    (mask,) = seen  # make_batch's row 1 ends inside its last segment, so the mask has padding
    assert torch.equal(mask, window.seg_pad[window.valid]) and mask.any()


def test_forward_process_and_one_step_prediction_by_hand():
    """The CDAE's schedule is the cosine one written out; a_k = sqrt(abar_k) a_0 + sqrt(1 - abar_k) eps, and
    predict_clean inverts it: (a_k - sqrt(1 - abar_k) eps) / sqrt(abar_k)."""
    policy = GralpPolicy(small_config(num_train_timesteps=5, num_inference_steps=5))
    cdae = policy.cdae
    abar = _cosine_abar_by_hand(5)
    assert cdae.scheduler.alphas_cumprod.tolist() == pytest.approx(abar, rel=1e-4)  # float32
    g = torch.Generator().manual_seed(0)
    clean, eps = torch.rand(5, 2, A, generator=g) * 2 - 1, torch.randn(5, 2, A, generator=g)
    k = torch.arange(5)
    a_bar = torch.tensor(abar).view(-1, 1, 1)
    noisy = cdae.add_noise(clean, eps, k)
    torch.testing.assert_close(noisy, a_bar.sqrt() * clean + (1 - a_bar).sqrt() * eps)
    torch.testing.assert_close(cdae.predict_clean(noisy, eps, k), clean, rtol=1e-4, atol=1e-5)
    other = torch.randn(5, 2, A, generator=g)
    torch.testing.assert_close(cdae.predict_clean(noisy, other, k), (noisy - (1 - a_bar).sqrt() * other) / a_bar.sqrt(),
                               rtol=1e-4, atol=1e-5)  # abar_4 ~ 1e-4: dividing by its root magnifies float32 error


def test_zforce_is_the_barrier_on_the_one_step_prediction_at_the_middle_step(monkeypatch):
    """Eq. 6 with the CDAE's own schedule and a denoiser eps(a_k, k, s, z) = tanh(z) W: the one-step
    prediction a_0 = (a_k - sqrt(1 - abar_k) tanh(z) W) / sqrt(abar_k) at k = K // 2 has
    J^T v = -c (1 - tanh(z)^2) * (W v) with c = sqrt(1 - abar_k) / sqrt(abar_k), so the barrier is
    -mean_n log(||J^T v_n|| + eps) for the loss's own projection draws v_n (reproduced from the seed). Its
    gradient reaches W (the decoder), not what z was computed from (the encoder: z is detached)."""
    policy = GralpPolicy(small_config(num_train_timesteps=5, num_inference_steps=5))
    cdae, n, h, dz, eps_floor = policy.cdae, 4, policy.config.horizon, policy.config.latent_dim, 1e-3
    w = torch.randn(dz, h * A, generator=torch.Generator().manual_seed(1), requires_grad=True)
    steps = []

    def tanh_of_z(noisy, k, state, z, keep):
        steps.append(k)
        return (torch.tanh(z) @ w).view_as(noisy)

    monkeypatch.setattr(cdae.denoiser, "forward", tanh_of_z)
    encoder = torch.randn(n, dz, requires_grad=True)
    z = 1.5 * encoder  # z computed from the encoder's output
    torch.manual_seed(3)
    torch.randn(n, h, A)  # the loss's diffusion noise, then its projection v
    v = torch.randn(n, h * A)
    abar = _cosine_abar_by_hand(5)[5 // 2]
    c = math.sqrt(1 - abar) / math.sqrt(abar)
    g = (c * (1 - torch.tanh(z.detach()) ** 2) * (v @ w.detach().T)).norm(dim=-1)
    torch.manual_seed(3)
    loss, norm = zforce_loss(cdae, torch.zeros(n, h, A), torch.zeros(n, S + E), z, torch.ones(n, 1), eps_floor)
    assert [k.tolist() for k in steps] == [[2] * n]
    assert loss.item() == pytest.approx(-torch.log(g + eps_floor).mean().item(), rel=1e-5)
    assert norm.item() == pytest.approx(g.mean().item(), rel=1e-5)
    grad_w, grad_encoder = torch.autograd.grad(loss, [w, encoder], allow_unused=True)
    assert grad_encoder is None and grad_w.abs().sum() > 0


def test_stage1_loss_feeds_eq5_and_the_kl_from_the_window(monkeypatch):
    """Stage 1 on make_batch's window, worked out from the batch: each segment that starts inside the episode is
    noised as a_k = sqrt(abar_k) a + sqrt(1 - abar_k) e (abar by hand), the denoiser sees (a_k, k, s_t, z) with
    s_t the segment's start state and z a draw of the posterior (not its mean), Eq. 5's target is that e and its
    prediction the denoiser's output; the logged KL is KL(q(z | tau) || p(z | s_t)) in closed form, the posterior
    first; and the denoiser's output depends on k."""
    torch.manual_seed(0)
    cfg = small_config(num_train_timesteps=5, num_inference_steps=5, use_zforce=False, state_dropout=0.0)
    policy = GralpPolicy(cfg).train()
    for block in policy.cdae.denoiser.blocks:  # FiLM starts at zero: give it weights so the conditioning matters
        nn.init.normal_(block.film.weight, std=0.5)
    batch = make_batch(cfg)
    seen, losses = [], []
    original = policy.cdae.denoiser.forward

    def recording(noisy, k, state, z, keep):
        out = original(noisy, k, state, z, keep)
        seen.append((noisy, k, state, z, keep, out))
        return out

    monkeypatch.setattr(policy.cdae.denoiser, "forward", recording)
    monkeypatch.setattr(modeling_gralp, "diffusion_loss",
                        lambda p, e, m: losses.append((p, e)) or diffusion_loss(p, e, m))
    _, info = policy.forward(batch)
    ((noisy, k, state, z, keep, out),), ((pred, target),) = seen, losses

    window = _reference_window(policy, batch)
    trained = window.valid
    s0, seg_s, seg_a, seg_pad = window.s[trained], window.seg_s[trained], window.seg_a[trained], window.seg_pad[trained]
    torch.testing.assert_close(state, s0)
    assert ((k >= 0) & (k < 5)).all() and torch.equal(keep, torch.ones(len(k), 1))
    abar = torch.tensor(_cosine_abar_by_hand(5))[k].view(-1, 1, 1)
    torch.testing.assert_close(noisy, abar.sqrt() * seg_a + (1 - abar).sqrt() * target, rtol=1e-4, atol=1e-5)
    assert pred is out
    with torch.no_grad():
        q = policy.cdae.posterior(seg_s, seg_a, seg_pad)
        p = policy.cdae.prior(s0)
    standardized = (z.detach() - q.mean) / q.stddev
    assert standardized.abs().mean() > 0.4  # a draw: E|N(0, 1)| = 0.8; the mean would give 0
    kl = _gaussian_kl_by_hand(q.mean, q.stddev, p.mean, p.stddev).mean()
    assert info["kl"] == pytest.approx(kl.item(), rel=1e-5)
    with torch.no_grad():
        at_1 = original(noisy, torch.ones_like(k), state, z, keep)
        at_3 = original(noisy, torch.full_like(k, 3), state, z, keep)
    assert (at_1 - at_3).abs().max() > 1e-3


@pytest.mark.parametrize(("use", "expected_share"), [(True, 0.5), (False, 0.0)])
def test_state_dropout_masks_the_decoders_state(monkeypatch, use, expected_share):
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(state_dropout=0.5, use_state_dropout=use, use_zforce=False)).train()
    seen = []
    original = policy.cdae.denoiser.forward

    def recording(noisy, k, state, z, keep):
        seen.append(keep.detach().clone())
        return original(noisy, k, state, z, keep)

    monkeypatch.setattr(policy.cdae.denoiser, "forward", recording)
    policy.forward(make_batch(policy.config, b=128))
    keep = torch.cat(seen)
    assert len(keep) > 200
    assert float((keep == 0).float().mean()) == pytest.approx(expected_share, abs=0.07)
    # a dropped state does not reach the decoder: the output is the same for any state
    den = policy.cdae.denoiser
    for block in den.blocks:  # FiLM starts at zero: give it weights so the conditioning matters
        nn.init.normal_(block.film.weight, std=0.5)
    x, k, z = torch.randn(2, policy.config.horizon, A), torch.tensor([3, 3]), torch.randn(2, policy.config.latent_dim)
    dropped = torch.zeros(2, 1)
    s1, s2 = torch.randn(2, S + E), torch.randn(2, S + E)
    torch.testing.assert_close(original(x, k, s1, z, dropped), original(x, k, s2, z, dropped))
    assert (original(x, k, s1, z, torch.ones(2, 1)) - original(x, k, s2, z, torch.ones(2, 1))).abs().max() > 1e-4


def test_zforce_ignores_padded_steps():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config())
    for block in policy.cdae.denoiser.blocks:
        nn.init.normal_(block.film.weight, std=0.5)
    n, h = 4, policy.config.horizon
    args = (policy.cdae, torch.rand(n, h, A) * 2 - 1, torch.randn(n, S + E), torch.randn(n, policy.config.latent_dim),
            torch.ones(n, 1), 1e-3)
    _, norm_all_padded = zforce_loss(*args, action_is_pad=torch.ones(n, h, dtype=torch.bool))
    _, norm_none_padded = zforce_loss(*args, action_is_pad=torch.zeros(n, h, dtype=torch.bool))
    assert norm_all_padded.item() == 0.0 and norm_none_padded.item() > 0.0


@pytest.mark.parametrize("max_norm", [None, "between"])
def test_zforce_cap_stops_the_barrier_above_max_norm(max_norm):
    """A decoder whose one-step prediction is a0[n, h, a] = c z[n, 0]: its Jacobian in z is c in the first latent
    dimension for every output, so with the projection v ~ N(0, I) the estimated norm is g_n = |c| |sum v_n|,
    the loss -mean log(min(g_n, cap) + eps), and its gradient in c -mean [g_n < cap] S_n / (c S_n + eps) with
    S_n = |sum v_n|: samples above the cap no longer push (the authors' clamp; ``zforce_max_norm``)."""
    from types import SimpleNamespace

    n, h, a, eps, seed = 6, 3, 2, 1e-3, 7
    c = torch.tensor(1.5, requires_grad=True)
    fake = SimpleNamespace(
        config=SimpleNamespace(num_train_timesteps=2),
        add_noise=lambda clean, noise, k: clean,
        denoiser=lambda noisy, k, state, z, keep: c * z[:, :1, None].expand_as(noisy),
        predict_clean=lambda noisy, eps_pred, k: eps_pred)
    torch.manual_seed(seed)
    torch.randn(n, h, a)  # zforce_loss's draw of the diffusion noise, then its projection v
    s = torch.randn(n, h, a).sum(dim=(1, 2)).abs().double()
    g = 1.5 * s
    cap = None if max_norm is None else float(g.sort().values[2:4].mean())  # between the 3rd and 4th norm
    kept = torch.ones(n, dtype=torch.bool) if cap is None else g < cap
    expected_loss = -torch.log((g if cap is None else g.clamp(max=cap)) + eps).mean()
    expected_grad = -(kept * s / (1.5 * s + eps)).mean()

    z = torch.randn(n, 5)
    torch.manual_seed(seed)
    loss, norm = zforce_loss(fake, torch.zeros(n, h, a), torch.zeros(n, 4), z, torch.ones(n, 1), eps, max_norm=cap)
    (grad,) = torch.autograd.grad(loss, c)
    assert loss.item() == pytest.approx(expected_loss.item(), rel=1e-5)
    assert norm.item() == pytest.approx(g.mean().item(), rel=1e-5)  # logged uncapped
    assert grad.item() == pytest.approx(expected_grad.item(), rel=1e-5)
    assert kept.sum() == (n if cap is None else 3)


def test_policy_passes_zforce_max_norm_to_the_barrier():
    """With a cap far below any Jacobian norm, the policy's Z-force loss is exactly -log(cap + eps)."""
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(zforce_max_norm=1e-6, zforce_eps=1e-3)).train()
    for block in policy.cdae.denoiser.blocks:  # FiLM starts at zero (the decoder ignores z): make z matter
        nn.init.normal_(block.film.weight, std=0.5)
    _, info = policy.forward(make_batch(policy.config))
    assert info["zforce_jacobian_norm"] > 1e-4
    assert info["zforce_loss"] == pytest.approx(-math.log(1e-6 + 1e-3), rel=1e-6)


# ---- acting ------------------------------------------------------------------------------------
def test_decode_is_ddim_of_the_denoiser_given_s_and_z():
    """Deterministic DDIM (eta = 0) written out: x0 = (x - sqrt(1 - abar) eps) / sqrt(abar), clipped to [-1, 1];
    x <- sqrt(abar_prev) x0 + sqrt(1 - abar_prev) eps, with abar = 1 after the last step."""
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(num_train_timesteps=20, num_inference_steps=4))
    cdae = policy.cdae
    for block in cdae.denoiser.blocks:
        nn.init.normal_(block.film.weight, std=0.5)
    s, z = torch.randn(3, S + E), torch.randn(3, policy.config.latent_dim)
    abar = cdae.scheduler.alphas_cumprod
    steps = [19, 14, 9, 4]  # "trailing" spacing of 4 out of 20 steps
    x = cdae.decode_noise[0].expand(3, -1, -1)
    with torch.no_grad():
        for i, k in enumerate(steps):
            eps = cdae.denoiser(x, torch.full((3,), k), s, z, torch.ones(3, 1))
            x0 = ((x - (1 - abar[k]).sqrt() * eps) / abar[k].sqrt()).clamp(-1, 1)
            a_prev = abar[steps[i + 1]] if i + 1 < len(steps) else torch.tensor(1.0)
            x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
    torch.testing.assert_close(cdae.decode(s, z), x, rtol=1e-5, atol=1e-6)
    assert (cdae.decode(s, z) - cdae.decode(s, z + 1.0)).abs().max() > 1e-3
    # ... which is diffusers' DDIMScheduler.step at eta = 0, from every start of a multi-start decode, also where
    # the steps are uneven (3 of 20: steps 19, 12, 6, whose "previous" steps in diffusers are 13, 6, 0)
    policy.config.num_inference_steps = 3
    policy.set_acting(decode_starts=3)
    x = cdae.decode_noise.repeat(3, 1, 1)  # sample i uses rows 3i .. 3i + 2
    cdae.scheduler.set_timesteps(3)
    assert cdae.scheduler.timesteps.tolist() == [19, 12, 6]
    with torch.no_grad():
        for k in cdae.scheduler.timesteps:
            eps = cdae.denoiser(x, k.expand(9), s.repeat_interleave(3, 0), z.repeat_interleave(3, 0), torch.ones(9, 1))
            x = cdae.scheduler.step(eps, k, x, eta=0.0).prev_sample
    torch.testing.assert_close(cdae.decode_chains(s, z), x.view(3, 3, *x.shape[1:]), rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(cdae.decode(s, z), x.view(3, 3, *x.shape[1:]).mean(1), rtol=1e-5, atol=1e-6)


def test_cem_returns_its_best_candidate():
    seen = []

    def score(c):  # peaked far from the start; the planner mean scores badly
        seen.append(c)
        return -((c - 3.0) ** 2).sum(-1)

    best, best_score = cem_refine(score, torch.zeros(1, 2), torch.ones(1, 2), iterations=3, population=32,
                                  elite_fraction=0.25, min_std=0.05)
    candidates = torch.cat([c.view(-1, 2) for c in seen])
    top = score(candidates.unsqueeze(0)).max()
    assert best_score.item() == pytest.approx(top.item()) and best_score.item() > -18.0  # the mean scores -18
    torch.testing.assert_close(score(best.unsqueeze(1)).squeeze(1), best_score)


def test_cem_first_round_uses_the_std_floor():
    seen = []

    def score(c):
        seen.append(c)
        return torch.zeros(c.shape[:2])

    torch.manual_seed(0)
    cem_refine(score, torch.zeros(1, 3), torch.full((1, 3), 1e-4), iterations=1, population=4000,
               elite_fraction=0.1, min_std=0.5)
    first_round = seen[1][0]  # seen[0] is the planner mean itself
    assert first_round.std(dim=0).tolist() == pytest.approx([0.5] * 3, rel=0.05)


def test_cem_refits_to_its_elites_with_the_std_floor():
    """Round two samples around the elites of round one: mean = their mean, std = their (population) std per
    dimension, floored at ``min_std``. The score only cares about dimension 0, so there the 10 elites of 200 sit
    close together (floored at 0.3) and in dimension 1 they keep a spread of about 1 (not floored). The draws of
    both rounds are reproduced from the seed."""
    seen = []

    def value(c):
        return -100.0 * (c[..., 0] - 1.0) ** 2

    def score(c):
        seen.append(c)
        return value(c)

    torch.manual_seed(0)
    eps1, eps2 = torch.randn(1, 200, 2), torch.randn(1, 200, 2)
    round1 = eps1  # mean 0, std 1 (above the floor)
    elites = round1[0, value(round1)[0].topk(10).indices]
    mean, std = elites.mean(dim=0), elites.std(dim=0, unbiased=False)
    assert std[0] < 0.3 < std[1]
    round2 = mean + torch.stack([torch.tensor(0.3), std[1]]) * eps2
    torch.manual_seed(0)
    cem_refine(score, torch.zeros(1, 2), torch.ones(1, 2), iterations=2, population=200, elite_fraction=0.05,
               min_std=0.3)
    torch.testing.assert_close(seen[1], round1)
    torch.testing.assert_close(seen[2], round2)


@pytest.mark.parametrize("use_cem", [True, False])
def test_acting_decodes_the_cem_latent_or_the_planner_mean(monkeypatch, use_cem):
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(use_cem=use_cem, cem_min_std=0.5)).eval()
    target = torch.full((policy.config.latent_dim,), 2.0)
    monkeypatch.setattr(policy.critic, "q_min_candidates", lambda s, z: -((z - target) ** 2).sum(-1))
    decoded = []
    original = policy.cdae.decode
    monkeypatch.setattr(policy.cdae, "decode", lambda s, z, **k: decoded.append(z) or original(s, z, **k))
    planned = []
    original_planner = policy.planner.forward
    monkeypatch.setattr(policy.planner, "forward",
                        lambda *a, **k: planned.append(original_planner(*a, **k)) or planned[-1])
    policy.predict_action_chunk(obs(b=2))
    mean = planned[0].mean[:, -1]
    if use_cem:
        assert ((decoded[0] - target) ** 2).sum(-1).max() < ((mean - target) ** 2).sum(-1).min()
    else:
        torch.testing.assert_close(decoded[0], mean, rtol=0, atol=0)


def _fix_planner_output(policy: GralpPolicy, logits: list[float], means: list[float], stds: list[float]) -> None:
    """Make the mixture planner output these components (the same in every latent dimension) for any input:
    the head's last layer gets zero weights and a bias of (logits, then each component's mean and raw std)."""
    planner, dz = policy.planner, policy.config.latent_dim
    mean = torch.tensor(means)[:, None].expand(-1, dz)
    raw = torch.log(torch.expm1(torch.tensor(stds) - planner.min_std))[:, None].expand(-1, dz)  # softplus^-1
    last = planner.head[-1]
    with torch.no_grad():
        last.weight.zero_()
        last.bias.copy_(torch.cat([torch.tensor(logits), torch.cat([mean, raw], dim=-1).flatten()]))


def test_mixture_planner_head_nll_and_kl_bound_by_hand():
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(planner_components=2)).eval()
    dz = policy.config.latent_dim
    _fix_planner_output(policy, [0.0, math.log(3.0)], [-1.0, 2.0], [1.0, 0.5])  # weights 1/4, 3/4
    plan = policy.planner(torch.randn(1, 1, S + E), torch.zeros(1, 1, dz), torch.zeros(1, 1, dtype=torch.bool),
                          torch.zeros(1, 1, dtype=torch.bool))
    weights, means, stds = plan_components(plan)
    assert weights[0, 0].tolist() == pytest.approx([0.25, 0.75])
    assert means[0, 0, :, 0].tolist() == pytest.approx([-1.0, 2.0])
    assert stds[0, 0, :, 0].tolist() == pytest.approx([1.0, 0.5], rel=1e-5)
    # -log p(z) at z = 0.9 in every dim, where both components count: per dim log N(0.9; -1, 1) = -log(2 pi) / 2
    # - 1.9^2 / 2 and log N(0.9; 2, 1/2) = -log(2 pi) / 2 + log 2 - 2 * 1.1^2
    half_log_2pi = 0.5 * math.log(2 * math.pi)
    log_a, log_b = dz * (-half_log_2pi - 0.5 * 1.9**2), dz * (-half_log_2pi + math.log(2.0) - 2 * 1.1**2)
    nll = -math.log(0.25 * math.exp(log_a) + 0.75 * math.exp(log_b))
    assert min(-math.log(0.25) - log_a, -math.log(0.75) - log_b) > nll + 0.1  # neither component alone
    # KL bound to N(0, 1): 1/4 KL(N(-1, 1) || N(0, 1)) + 3/4 KL(N(2, 1/2) || N(0, 1)), KL = -log s + (s^2 + m^2 - 1)/2
    kl = dz * (0.25 * 0.5 + 0.75 * (math.log(2.0) + (0.25 + 4.0 - 1.0) / 2))
    standard = diag_gaussian(torch.zeros(1, 1, dz), torch.ones(1, 1, dz))
    assert plan_kl(plan, standard).item() == pytest.approx(kl, rel=1e-5)
    loss, mean_kl = awr_planner_loss(plan, torch.full((1, 1, dz), 0.9), torch.full((1, 1), 2.0), standard,
                                     kl_weight=0.5,
                                     valid=torch.ones(1, 1, dtype=torch.bool))
    assert mean_kl.item() == pytest.approx(kl, rel=1e-5)
    assert loss.item() == pytest.approx(2.0 * nll + 0.5 * kl, rel=1e-5)
    assert proposal_matching_loss(standard, plan, torch.ones(1, 1, dtype=torch.bool)).item() == pytest.approx(
        kl, rel=1e-5)


def test_mixture_cem_searches_inside_each_component_and_skips_light_ones():
    target = torch.tensor([3.0, 3.0])

    def score(c):
        return -((c - target) ** 2).sum(-1)

    weights = torch.tensor([[0.9, 0.1]])
    means, stds = torch.tensor([[[0.0, 0.0], [3.0, 3.0]]]), torch.full((1, 2, 2), 0.3)
    settings = dict(iterations=3, population=32, elite_fraction=0.25, min_std=0.05)
    # The light component's mean is the peak, and it is chosen over the heavy one's search (CEM from one Gaussian at
    # the mixture's mean would not reach it in three rounds).
    torch.manual_seed(0)
    z, best = mixture_cem_refine(score, weights, means, stds, **settings, min_weight=0.05)
    assert z[0].tolist() == pytest.approx(target.tolist()) and best.item() == pytest.approx(0.0)
    # Below min_weight it is not chosen: the heavy component's CEM, near the origin, is.
    torch.manual_seed(0)
    z, best = mixture_cem_refine(score, weights, means, stds, **settings, min_weight=0.2)
    assert best.item() < -4.0 and z[0].norm() < 2.0
    torch.testing.assert_close(score(z[:, None])[:, 0], best)
    # The heaviest component may always be chosen, whatever the floor.
    torch.manual_seed(0)
    z_floor, _ = mixture_cem_refine(score, weights, means, stds, **settings, min_weight=0.95)
    torch.testing.assert_close(z_floor, z)
    # One component is cem_refine, draw for draw.
    torch.manual_seed(1)
    expected = cem_refine(score, means[:, 0], stds[:, 0], **settings)
    torch.manual_seed(1)
    got = mixture_cem_refine(score, torch.ones(1, 1), means[:, :1], stds[:, :1], **settings, min_weight=0.05)
    torch.testing.assert_close(got, expected, rtol=0, atol=0)


def test_mixture_cem_keeps_each_rows_components_and_states_apart():
    # two envs, three components each, different per env; the score peaks at a different latent per env
    targets = torch.tensor([[4.0, 0.0], [-4.0, 1.0]])

    def score(c):  # (B, N, D) -> (B, N), row b scored against its own target
        return -((c - targets[:, None]) ** 2).sum(-1)

    weights = torch.tensor([[0.5, 0.3, 0.2], [0.02, 0.49, 0.49]])
    means = torch.tensor([[[0.0, 0.0], [3.0, 0.0], [-3.0, 0.0]],
                          [[-4.0, 1.0], [0.0, 0.0], [-2.0, 1.0]]])
    z, best = mixture_cem_refine(score, weights, means, torch.full((2, 3, 2), 0.1), iterations=0, population=8,
                                 elite_fraction=0.25, min_std=0.05, min_weight=0.05)
    # row 0: component 1 (3, 0) is nearest (4, 0); row 1: component 0 sits on the peak but weighs 0.02 < 0.05,
    # so component 2 (-2, 1)
    torch.testing.assert_close(z, torch.tensor([[3.0, 0.0], [-2.0, 1.0]]))
    torch.testing.assert_close(best, torch.tensor([-1.0, -4.0]))


@pytest.mark.parametrize("use_cem", [True, False])
def test_mixture_planner_acts_from_its_best_eligible_component(monkeypatch, use_cem):
    torch.manual_seed(0)
    policy = GralpPolicy(small_config(planner_components=3, use_cem=use_cem, cem_min_std=0.05,
                                      planner_min_component_weight=0.2)).eval()
    # weights 0.6, 0.3, 0.1 at means 0, 2, 4; the critic's peak is at the light component (below the floor)
    _fix_planner_output(policy, [math.log(0.6), math.log(0.3), math.log(0.1)], [0.0, 2.0, 4.0], [0.1, 0.1, 0.1])
    target = torch.full((policy.config.latent_dim,), 4.0)
    monkeypatch.setattr(policy.critic, "q_min_candidates", lambda s, z: -((z - target) ** 2).sum(-1))
    decoded = []
    original = policy.cdae.decode
    monkeypatch.setattr(policy.cdae, "decode", lambda s, z, **k: decoded.append(z) or original(s, z, **k))
    policy.predict_action_chunk(obs(b=2))
    if use_cem:  # the eligible component nearest the peak (mean 2), searched by its own CEM
        assert ((decoded[0] - 2.0).abs() < 0.8).all() and (decoded[0] > 2.0).float().mean() > 0.5
    else:  # Critic Ignore: the heaviest component's mean
        torch.testing.assert_close(decoded[0], torch.zeros_like(decoded[0]), rtol=0, atol=1e-6)


def test_horizon_one_plans_every_step_with_one_step_targets(monkeypatch):
    torch.manual_seed(0)
    cfg = small_config(horizon=1, planner_context=2, stage1_steps=0)
    policy = GralpPolicy(cfg)
    assert cfg.observation_delta_indices == [-1, 0, 1] and cfg.action_delta_indices == [-1, 0]
    batch = make_batch(cfg, b=4)
    w = policy._window(batch)
    y, _ = policy.h_step_targets(w, batch)
    v_next = policy.critic_target.v(w.boundary[:, 1:])
    n = (~batch["next.reward_is_pad"]).float().view(4, 2)  # 1 reward per segment, 0 past the episode end
    bootstrap = torch.ones(4, 2)
    bootstrap[:, -1] = (~batch["observation.state_is_pad"][:, -1]).float()  # episode_end="terminal"
    expect = batch["next.reward"].view(4, 2) * n + cfg.discount ** n * v_next * bootstrap
    torch.testing.assert_close(y.detach(), expect.detach())
    policy.eval()
    calls = []
    original = policy.predict_action_chunk
    monkeypatch.setattr(policy, "predict_action_chunk", lambda b, **k: calls.append(1) or original(b, **k))
    for t in range(3):
        assert policy.select_action(obs(b=2, seed=t)).shape == (2, A)
    assert len(calls) == 3


def test_rtg_token_is_the_target_in_training_and_v_when_acting(monkeypatch):
    torch.manual_seed(0)
    cfg = small_config(use_rtg=True, stage1_steps=0, planner_dropout=0.0)
    policy = GralpPolicy(cfg)
    seen = []
    original = policy.planner.forward
    monkeypatch.setattr(policy.planner, "forward", lambda *a, rtg=None: seen.append(rtg) or original(*a, rtg=rtg))
    batch = make_batch(cfg)
    policy.train()
    loss, _ = policy.forward(batch)
    y, _ = policy.h_step_targets(policy._window(batch), batch)
    torch.testing.assert_close(seen[0], y)
    loss.backward()
    assert policy.planner.rtg_emb.weight.grad.abs().sum() > 0
    policy.eval()
    o = obs(b=2)
    policy.predict_action_chunk(o)
    state = torch.cat([o["observation.state"], o["observation.environment_state"]], -1)
    torch.testing.assert_close(seen[-1][:, -1], policy.critic.v(state))
    train_steps(policy, 1)  # and it trains end to end


def test_every_mutation_is_listed_here():
    import importlib.util
    import sys

    from conftest import REPO_ROOT

    spec = importlib.util.spec_from_file_location("check_mutations", REPO_ROOT / "scripts" / "check_mutations.py")
    module = importlib.util.module_from_spec(spec)
    sys.modules["check_mutations"] = module
    spec.loader.exec_module(module)
    # each entry "- ``name``, what changes: ``test_a``, ``test_b``" names exactly the tests the script runs for
    # that mutation; "the same test(s)" stands for the entry above's
    entries, listed = __doc__.split("\n- ``")[1:], {}
    previous: set[str] = set()
    for entry in entries:
        name, text = entry.split("``", 1)
        tests = set(re.findall(r"``(test_\w+)``", text)) | (previous if "the same test" in text else set())
        listed[name], previous = tests, tests
    assert len(entries) == len(listed) == len(module.MUTATIONS)
    for mutation in module.MUTATIONS:
        assert mutation.name in listed, mutation.name
        assert listed[mutation.name] == {test.split("::")[1] for test in mutation.tests}, mutation.name
        # the text it replaces is still in the code, once (an edit elsewhere can make a mutation stale)
        assert (REPO_ROOT / mutation.file).read_text().count(mutation.old) == 1, mutation.name
