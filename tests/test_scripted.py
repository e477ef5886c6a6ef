"""The scripted experts' varied styles (gralp-collect --varied), on hand-made observations (no simulator)."""

import numpy as np
import pytest

from lerobot_gralp.data.scripted import PAUSE_PROB, POS_GAIN, LiftExpert, PickPlaceCanExpert, Style, draw_style

DOWN_QUAT = np.array([1.0, 0.0, 0.0, 0.0])  # xyzw: gripper pointing down, heading 0


def obs(eef, cube):
    return {"robot0_eef_pos": np.asarray(eef, float), "robot0_eef_quat": DOWN_QUAT, "cube_pos": np.asarray(cube, float)}


def test_clean_expert_draws_nothing_from_its_random_stream():
    rng = np.random.default_rng(0)
    expert = LiftExpert(rng=rng)
    state = rng.bit_generator.state
    expert.reset()
    for _ in range(5):
        expert.act(obs([0.0, 0.0, 1.0], [0.1, 0.0, 0.8]), env=None)
    assert rng.bit_generator.state == state
    assert expert.style == Style() and expert.hover == LiftExpert.HOVER and expert.phase == "above"


def test_clean_expert_moves_straight_above_the_cube():
    expert = LiftExpert()
    action = expert.act(obs([0.0, 0.0, 0.90], [0.05, -0.02, 0.82]), env=None)
    # target = cube + hover (0.08): error (0.05, -0.02, 0.0) times the gain, clipped to [-1, 1]
    np.testing.assert_allclose(action[:3], np.clip(POS_GAIN * np.array([0.05, -0.02, 0.0]), -1, 1), atol=1e-6)
    assert action[6] == -1.0  # open


def test_draw_style_is_a_function_of_the_stream_and_covers_both_strategies():
    styles = [draw_style(np.random.default_rng(s), (0.06, 0.12)) for s in range(40)]
    again = [draw_style(np.random.default_rng(s), (0.06, 0.12)) for s in range(40)]
    assert styles == again
    assert {s.strategy for s in styles} == {"top", "side"}
    for s in styles:
        assert 0.5 <= s.speed <= 1.0 and 0.06 <= s.hover <= 0.12
        if s.strategy == "side":
            assert 0.08 <= abs(s.via_y) <= 0.10 and s.yaw_offset == pytest.approx(np.pi / 2)
        else:
            assert s.via_y == 0.0 and s.yaw_offset == 0.0


def test_side_strategy_goes_to_the_waypoint_first_then_above():
    expert = LiftExpert()
    expert.style = Style("side", speed=0.5, hover=0.1, via_y=0.09, yaw_offset=np.pi / 2)
    expert.hover, expert.phase = 0.1, "via"  # as reset() sets them for a "side" style
    cube = [0.0, 0.0, 0.8]
    action = expert.act(obs([0.0, 0.0, 0.8 + 0.14], cube), env=None)
    # waypoint = cube + (0, 0.09, hover + 0.04): only y is off, at half the gain
    np.testing.assert_allclose(action[:3], [0.0, np.clip(0.5 * POS_GAIN * 0.09, -1, 1), 0.0], atol=1e-6)
    # a quarter turn about the vertical: the rotation command is along z
    assert abs(action[5]) > 0.9 and np.allclose(action[3:5], 0.0, atol=1e-6)
    expert.act(obs([0.0, 0.09, 0.94], cube), env=None)  # at the waypoint: on to "above"
    assert expert.phase == "above"


def test_pause_holds_the_arm_and_the_gripper_and_stops_the_phase_clock():
    expert = PickPlaceCanExpert(rng=np.random.default_rng(0))
    expert.style = Style("top", pause_prob=1.0, pause_steps=(3, 3))
    expert._last_gripper = 1.0
    steps = expert._phase_steps
    o = {"robot0_eef_pos": np.zeros(3), "robot0_eef_quat": DOWN_QUAT, "Can_pos": np.array([0.3, 0.3, 0.0])}
    for _ in range(3):
        action = expert.act(o, env=None)
        np.testing.assert_array_equal(action, [0, 0, 0, 0, 0, 0, 1.0])
    assert expert._phase_steps == steps


def test_varied_reset_draws_a_style_per_episode():
    expert = LiftExpert(varied=True)
    seen = set()
    for seed in range(12):
        expert.reset(rng=np.random.default_rng(seed))
        assert expert.style == draw_style(np.random.default_rng(seed), LiftExpert.HOVER_RANGE)
        assert expert.phase == ("via" if expert.style.strategy == "side" else "above")
        style = expert.style
        expert.reset()  # the same episode again (run_episode resets what the collector reset): same style
        assert expert.style == style
        seen.add(expert.style.strategy)
    assert seen == {"top", "side"}


def test_pause_prob_changes_the_pauses_only():
    """--pause-prob 0: the same stream draws the same strategy, speed and hover, and the arm never pauses."""
    for seed in range(12):
        default = draw_style(np.random.default_rng(seed), LiftExpert.HOVER_RANGE)
        still = draw_style(np.random.default_rng(seed), LiftExpert.HOVER_RANGE, pause_prob=0.0)
        assert default.pause_prob == PAUSE_PROB == 0.03 and still.pause_prob == 0.0
        assert still == Style(**{**default.to_dict(), "pause_prob": 0.0})
    o = obs([0.0, 0.0, 1.0], [0.1, 0.0, 0.8])
    for pause_prob, pauses in ((0.0, False), (1.0, True)):
        rng = np.random.default_rng(0)
        expert = LiftExpert(rng=rng, varied=True, pause_prob=pause_prob)
        assert expert.style.pause_prob == pause_prob
        state = rng.bit_generator.state
        held = [not expert.act(o, env=None)[:6].any() for _ in range(50)]
        assert any(held) is pauses  # far from the cube, only a pause commands a zero arm action
        assert (rng.bit_generator.state == state) is not pauses  # no pause: nothing drawn while acting
