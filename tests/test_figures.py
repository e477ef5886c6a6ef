"""The mechanism-figure scripts (scripts/fig_*.py): their measures against values worked out by hand, and one
tiny end-to-end run of each that can run without a simulator."""

import json
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "scripts"))
import fig_latent_pca as pca  # noqa: E402
import fig_ring_bandit as ring  # noqa: E402
import fig_zforce as zforce  # noqa: E402
import inprocess  # noqa: E402
from synthetic import write_synthetic_dataset  # noqa: E402


def test_silhouette_matches_hand_values():
    # a = 1 for every point; b = 4.5, 3.5, 3.5, 4.5 -> (3.5/4.5 + 2.5/3.5) / 2
    x, labels = np.array([[0.0], [1.0], [4.0], [5.0]]), np.array([0, 0, 1, 1])
    assert pca.silhouette(x, labels) == pytest.approx((3.5 / 4.5 + 2.5 / 3.5) / 2)
    # a singleton cluster scores 0, and its point counts in the others' b: point 5 has b = min(4.5, 4) = 4
    x, labels = np.array([[0.0], [1.0], [4.0], [5.0], [9.0]]), np.array([0, 0, 1, 1, 2])
    expected = (3.5 / 4.5 + 2.5 / 3.5 + 2.5 / 3.5 + 3 / 4 + 0) / 5
    assert pca.silhouette(x, labels) == pytest.approx(expected)
    # labels that do not follow the geometry score below 0
    assert pca.silhouette(np.array([[0.0], [1.0], [4.0], [5.0]]), np.array([0, 1, 0, 1])) < 0


def test_pca_2d_keeps_the_two_directions_of_largest_variance():
    rng = np.random.default_rng(0)
    m = rng.standard_normal((200, 2))
    q, _ = np.linalg.qr(m - m.mean(0))  # two centred, orthonormal columns
    x = np.zeros((200, 4))
    x[:, 2], x[:, 0] = 3 * q[:, 0], q[:, 1]  # variance along axis 2 > axis 0 > the others (none)
    y = pca.pca_2d(x + 5.0)
    assert np.allclose(np.abs(y[:, 0]), np.abs(x[:, 2]), atol=1e-6)
    assert np.allclose(np.abs(y[:, 1]), np.abs(x[:, 0]), atol=1e-6)


def test_phase_recorder_labels_each_action_with_the_phase_that_produced_it():
    class Expert:
        phase = "a"

        def reset(self, rng=None):
            self.phase = "a"

        def act(self, obs, env):
            self.phase = "b" if obs >= 2 else "a"
            return obs

    rec = pca.PhaseRecorder(Expert())
    rec.reset()
    assert [rec.act(t, None) for t in range(4)] == [0, 1, 2, 3]
    assert rec.phases == ["a", "a", "b", "b"]
    rec.reset()
    assert rec.phases == [] and rec.phase == "a"


def test_ring_reward_is_each_modes_height_at_its_centre_and_zero_between():
    assert np.allclose(ring.reward(ring.CENTRES), ring.HEIGHTS, atol=1e-5)
    assert ring.reward(np.zeros(2)) < 1e-5
    # halfway between two neighbouring centres: both bumps at distance 0.5, the higher one counts
    mid = (ring.CENTRES[2] + ring.CENTRES[3]) / 2
    d = np.linalg.norm(mid - ring.CENTRES[2])
    assert ring.reward(mid) == pytest.approx(max(ring.HEIGHTS[2], ring.HEIGHTS[3]) * np.exp(-d**2 / 0.08))


def test_ring_landing_needs_the_best_mode_and_the_support():
    data, modes = ring.ring_actions(50, np.random.default_rng(0))
    near_best = data[modes == ring.BEST][0] + np.array([0.01, 0.0])
    assert ring.landing(near_best, data, modes)["best_mode"]
    assert not ring.landing(np.zeros(2), data, modes)["best_mode"]  # the ring's centre: off the support
    off = ring.CENTRES[ring.BEST] * 1.5  # beyond the best mode, farther than SUPPORT_RADIUS from its data
    out = ring.landing(off, data, modes)
    assert out["mode"] == ring.BEST and not out["best_mode"] and out["support_distance"] > ring.SUPPORT_RADIUS
    second = ring.landing(ring.CENTRES[5], data, modes)
    assert second["mode"] == 5 and not second["best_mode"]


def _decoder_that_reads_z(root):
    """A fresh GRALP (H = 4) on the synthetic dataset, its decoder's weights perturbed: the zero-initialised output
    layers of a fresh decoder ignore z."""
    write_synthetic_dataset(root, n_episodes=10)
    data = inprocess.load("local/synthetic", str(root), eval_split=0.2)
    policy, pre, post = inprocess.build(data, 0, horizon=4, planner_context=2, latent_dim=4, stage1_steps=1,
                                        stage2_steps=0)
    policy.eval()
    torch.manual_seed(0)
    with torch.no_grad():
        for p in policy.cdae.denoiser.parameters():
            p.add_(0.1 * torch.randn_like(p))
    return data, policy, pre, post


def test_zforce_sensitivity_is_zero_for_a_decoder_that_ignores_z(tmp_path):
    data, policy, pre, post = _decoder_that_reads_z(tmp_path / "ds")
    radii = [0.0, 1.0, 2.0]
    out = zforce.sensitivity(policy, pre, post, data, radii, directions=3, segments=16, seed=0)
    assert out["delta_a"][0] == 0.0 and 0 < out["delta_a"][1] < out["delta_a"][2]
    decode = policy.cdae.decode
    policy.cdae.decode = lambda s, z, starts=None: decode(s, torch.zeros_like(z), starts)
    out = zforce.sensitivity(policy, pre, post, data, radii, directions=3, segments=16, seed=0)
    assert out["delta_a"] == [0.0, 0.0, 0.0]
    assert out["mse_posterior"] == pytest.approx(out["mse_shuffled"])
    # a decoder that repeats z as every step's action (latent_dim = action_dim = 2): ||delta a|| is ||delta z||
    policy.config.latent_dim = 2
    policy.cdae.decode = lambda s, z, starts=None: z[:, :2].unsqueeze(1).expand(-1, 4, -1)
    policy.encode_window = lambda w: torch.ones(w.boundary.shape[0], 2, 2)
    out = zforce.sensitivity(policy, pre, lambda x: x, data, radii, directions=3, segments=16, seed=0)
    assert out["delta_a"] == pytest.approx(radii)
    assert zforce.at({"radii": radii, "delta_a": [0.0, 0.2, 0.6]}, 1.5) == pytest.approx(0.4)


def test_zforce_measures_in_env_action_units(tmp_path):
    """Doubling the dataset's action spread doubles the decoded chunk's change for the same model."""
    data, policy, pre, post = _decoder_that_reads_z(tmp_path / "ds")
    base = zforce.sensitivity(policy, pre, post, data, [1.0], 3, 16, seed=0)["delta_a"][0]
    stats = {k: dict(v) for k, v in data.meta.stats.items()}
    for key in ("std", "min", "max"):
        stats["action"][key] = 2 * np.asarray(stats["action"][key])
    stats["action"]["mean"] = 2 * np.asarray(stats["action"]["mean"])
    from lerobot.policies.factory import make_pre_post_processors

    _, post2 = make_pre_post_processors(policy.config, dataset_stats=stats)
    doubled = zforce.sensitivity(policy, pre, post2, data, [1.0], 3, 16, seed=0)["delta_a"][0]
    assert doubled == pytest.approx(2 * base, rel=1e-5)


def test_ring_bandit_end_to_end_writes_a_row_per_seed_and_the_figure(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["fig_ring_bandit.py", "--seeds", "0", "--per-mode", "4", "--stage1", "2",
                                      "--stage2", "2", "--batch-size", "8", "--grid", "5", "--acting",
                                      'mode={"decode_aggregate": "mode"}',
                                      "--results", str(tmp_path / "res"), "--figure", str(tmp_path / "fig.png")])
    ring.main()
    row = json.loads((tmp_path / "res" / "seed0.json").read_text())
    assert set(row) >= {"cql", "no_cql", "bc", "data_actions"}
    assert set(row["cql"]["acting"]) == set(row["no_cql"]["acting"]) == {"mode"}  # drawn in panel A
    assert len(row["cql"]["maps"]["q_map"]) == 5 and len(row["cql"]["maps"]["cem_rounds"]) == 3
    assert (tmp_path / "fig.png").stat().st_size > 0
    out = capsys.readouterr().out
    assert "GRALP (CQL) | " in out and "mean min Q on the data per ring mode" in out
    assert row["earlier_defaults"] is False and "zforce_max_norm" not in row["toy"]
    # per-mode values: the data's actions grouped by their nearest mode centre (4 per mode here)
    data = np.asarray(row["data_actions"])
    modes = np.argmin(((data[:, None] - ring.CENTRES) ** 2).sum(-1), axis=1)
    critic = row["cql"]["critic"]
    expected = [ring.reward(data[modes == m]).mean() for m in range(len(ring.ANGLES))]
    assert critic["reward_by_mode"] == pytest.approx(expected, rel=1e-6)
    assert np.mean(critic["q_data_by_mode"]) == pytest.approx(critic["q_data_mean"], rel=1e-5)


def test_ring_bandit_trains_the_chosen_variants_and_acts_each_model_as_told(tmp_path, monkeypatch, capsys):
    monkeypatch.setattr(sys, "argv", ["fig_ring_bandit.py", "--seeds", "0", "--per-mode", "4", "--stage1", "2",
                                      "--stage2", "2", "--batch-size", "8", "--grid", "5", "--variants", "cql",
                                      "--acting", 'no_cem={"use_cem": false}', "--acting",
                                      'mode={"decode_aggregate": "mode"}', "--results", str(tmp_path / "res")])
    ring.main()
    row = json.loads((tmp_path / "res" / "seed0.json").read_text())
    assert "no_cql" not in row and set(row["cql"]["acting"]) == {"no_cem", "mode"}
    # acting without CEM through --acting is the record's own planner-mean landing, to the last bit
    assert row["cql"]["acting"]["no_cem"] == row["cql"]["planner_mean"]
    out = capsys.readouterr().out
    assert "GRALP (CQL) | " in out and "GRALP without CQL" not in out and "GRALP (CQL), acting mode | " in out
    monkeypatch.setattr(sys, "argv", ["fig_ring_bandit.py", "--seeds", "0", "--variants", "cql", "--acting",
                                      'x={"horizon": 2}', "--results", str(tmp_path / "res")])
    with pytest.raises(SystemExit):  # not an acting-time field
        ring.main()
    for bad in ("mode", 'mode={"decode_aggregate": mode}', "mode=[1]"):  # no JSON object: a usage error, no traceback
        monkeypatch.setattr(sys, "argv", ["fig_ring_bandit.py", "--acting", bad, "--results", str(tmp_path / "res")])
        with pytest.raises(SystemExit):
            ring.main()


def test_ring_bandit_refuses_to_mix_settings_in_one_results_folder(tmp_path, monkeypatch):
    # records without the key were made at the earlier defaults: a run at today's defaults may not add to them.
    # A run that gets past the check starts by writing the dataset: the sentinel stops it there.
    class Started(Exception):
        pass

    def started(*args, **kwargs):
        raise Started

    monkeypatch.setattr(ring, "write_dataset", started)
    res = tmp_path / "res"
    res.mkdir()

    def run(record: dict, *flags: str):
        (res / "seed0.json").write_text(json.dumps(record))
        monkeypatch.setattr(sys, "argv", ["fig_ring_bandit.py", *flags, "--seeds", "1", "--results", str(res)])
        ring.main()

    with pytest.raises(SystemExit, match="made with --earlier-defaults"):
        run({"seed": 0})
    with pytest.raises(SystemExit, match="made without --earlier-defaults"):
        run({"seed": 0, "earlier_defaults": False}, "--earlier-defaults")
    with pytest.raises(Started):  # the same setting as the folder's: the run goes ahead
        run({"seed": 0}, "--earlier-defaults")
    with pytest.raises(Started):
        run({"seed": 0, "earlier_defaults": False})
