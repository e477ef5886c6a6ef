"""scripts/expert_gap.py's end-of-episode line against positions worked out by hand (the rollouts: test_eval_cli)."""

from __future__ import annotations

import sys
from pathlib import Path
from types import SimpleNamespace

import numpy as np
import pytest

from lerobot_gralp.data.scripted import EXPERTS
from lerobot_gralp.envs.robosuite_env import RobosuiteGymEnv

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import expert_gap  # noqa: E402


@pytest.fixture(scope="module")
def can_sim():
    env = RobosuiteGymEnv(task="PickPlaceCan", render_mode=None)
    env.reset(seed=0)
    yield env.robosuite_env
    env.close()


def _end(task, sim, can, gripper, heights):
    raw = {EXPERTS[task].OBJECT_KEY: np.asarray(can, float), "robot0_eef_pos": np.asarray(gripper, float)}
    return expert_gap._object_end(task, SimpleNamespace(raw_observation=raw, robosuite_env=sim), heights)


# RoboSuite 1.5.1's PickPlaceCan: the can is object 3 (Milk, Bread, Cereal, Can), bin 2's quadrant 3 is
# x 0.10-0.295, y 0.28-0.525 (bin 2 at (0.1, 0.28, 0.8), 0.39 x 0.49 m): its centre is (0.1975, 0.4025)
CENTRE, BASE = np.array([0.1975, 0.4025]), 0.8


def test_the_cans_quadrant_is_the_one_worked_out_by_hand(can_sim):
    assert can_sim.object_id == 3
    np.testing.assert_allclose(can_sim.target_bin_placements[can_sim.object_id][:2], CENTRE)
    assert can_sim.bin2_pos[2] == BASE


def test_a_can_set_down_in_its_quadrant_with_the_gripper_away(can_sim):
    can = np.r_[CENTRE + [0.03, 0.04], BASE + 0.06]  # a 3-4-5 triangle: 5 cm from the centre, 6 cm up
    heights = [0.86, 0.85, 0.983, 0.95]  # pressed down 1 cm first: the lift counts from where it started
    line = _end("PickPlaceCan", can_sim, can, can + [0.0, 0.0, 0.05], heights)
    assert line == ("object: lifted 12.3 cm at most; at the end 0.050 m from the gripper, 5.0 cm from its quadrant's "
                    "centre, 6.0 cm above bin 2's base, in its quadrant True")


def test_a_can_held_too_high_or_set_outside_its_quadrant_is_not_in_it(can_sim):
    hover = np.r_[CENTRE, BASE + 0.137]  # over its centre, but above the 10 cm the success test allows
    line = _end("PickPlaceCan", can_sim, hover, hover + [0.0, 0.009, 0.0], [0.86, 0.9])
    assert line.endswith("0.009 m from the gripper, 0.0 cm from its quadrant's centre, 13.7 cm above bin 2's base, "
                         "in its quadrant False"), line
    # the quadrant reaches 9.75 cm either side of its centre along x: 18 cm off it is past its edge
    outside = np.r_[CENTRE + [0.18, 0.0], BASE + 0.06]
    line = _end("PickPlaceCan", can_sim, outside, outside + [0.0, 0.0, 0.024], [0.86, 0.9])
    assert line.endswith("18.0 cm from its quadrant's centre, 6.0 cm above bin 2's base, in its quadrant False"), line


def test_lift_reports_only_the_lift_and_the_distance():
    line = _end("Lift", None, [0.0, 0.0, 0.85], [0.0, 0.03, 0.89], [0.82, 0.85, 0.84])
    assert line == "object: lifted 3.0 cm at most; at the end 0.050 m from the gripper"


def test_gripper_closes_are_counted_per_phase_in_the_experts_order():
    order = ("above", "descend", "grasp", "lift", "release", "retreat")
    phases = ["above", "above", "descend", "grasp", "grasp", "lift", "retreat", "retreat", "retreat"]
    policy = [False, True, False, True, True, True, True, False, True]
    expert = [False, False, False, False, True, True, False, False, False]  # entering grasp: still descend's open
    assert expert_gap._closes_by_phase(order, phases, list(zip(policy, expert, strict=True))) == (
        "policy closes the gripper, per expert phase: above 1/2 (expert 0), descend 0/1 (expert 0), "
        "grasp 2/2 (expert 1), lift 1/1 (expert 1), retreat 2/3 (expert 0)")


def test_release_pauses_counts_the_pauses_before_each_release_worked_out_by_hand():
    from expert_gap import release_pauses

    def frame(arm, gripper):
        return [arm] * 6 + [gripper]

    # episode 0: open, close at frame 1, still at 2 and 3, moving at 4, opens at 5 (a pause before its release)
    # episode 1: closes at 0, moves for 10 steps, still at 11 (more than 8 before the release at 20), opens at 20
    # episode 2: never opens again after closing (no release)
    ep0 = [frame(0.1, -1), frame(0.1, 1), frame(0, 1), frame(0, 1), frame(0.2, 1), frame(0.1, -1)]
    ep1 = [frame(0.3, 1)] * 11 + [frame(0, 1)] + [frame(0.3, 1)] * 8 + [frame(0.3, -1)]
    ep2 = [frame(0.1, 1), frame(0, 1)]
    action = np.array(ep0 + ep1 + ep2, dtype=float)
    episode = np.array([0] * len(ep0) + [1] * len(ep1) + [2] * len(ep2))
    assert release_pauses(action, episode) == (2, 1, 3, 4 + 20)
