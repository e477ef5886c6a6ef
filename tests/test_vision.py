"""Cameras: the image encoder (crops, shapes, gradients, local pretrained weights), GRALP with cameras (the encoder
trains in stage 1 only, acting is deterministic), and a state-only policy that trains and acts exactly as before
cameras existed."""

from __future__ import annotations

import math
import subprocess
import sys

import pytest
import torch
from conftest import REPO_ROOT, subprocess_env
from lerobot.configs.types import FeatureType, PolicyFeature
from synthetic import optimize
from test_policy import E, S, make_batch, obs, small_config

from lerobot_gralp.modeling_gralp import GralpPolicy
from lerobot_gralp.vision import CameraEncoder, ImageEncoder, crop, resize

CAM = "observation.images.front"
IMG = (3, 24, 24)


def camera_config(**overrides):
    features = {
        "observation.state": PolicyFeature(FeatureType.STATE, (S,)),
        "observation.environment_state": PolicyFeature(FeatureType.ENV, (E,)),
        CAM: PolicyFeature(FeatureType.VISUAL, IMG),
    }
    kwargs = dict(input_features=features, crop_shape=(20, 20), vision_feature_dim=8,
                  spatial_softmax_num_keypoints=4, stage1_steps=2, stage2_steps=2)
    kwargs.update(overrides)
    return small_config(**kwargs)


def with_images(batch: dict, seed: int) -> dict:
    g = torch.Generator().manual_seed(100 + seed)
    lead = batch["observation.state"].shape[:-1]
    return {**batch, CAM: torch.rand(*lead, *IMG, generator=g)}


# ---- crops -------------------------------------------------------------------------------------
def test_centre_crop_by_hand():
    x = torch.arange(2 * 1 * 5 * 5, dtype=torch.float32).view(2, 1, 5, 5)
    out = crop(x, (2, 3), random=False)
    # rows 1..2 (3 spare rows: 1 above, 2 below), columns 1..3 of each 5 x 5 image
    assert torch.equal(out[0, 0], torch.tensor([[6.0, 7.0, 8.0], [11.0, 12.0, 13.0]]))
    assert torch.equal(out[1], x[1, :, 1:3, 1:4])


def test_resize_is_antialiased_bilinear_by_hand():
    # 2x2 -> 1x1: the triangle filter, widened by the scale 2, weighs the four pixels equally
    assert torch.equal(resize(torch.arange(4.0).view(1, 1, 2, 2), (1, 1)).view(()), torch.tensor(1.5))
    # 4x4 -> 2x2: pixel centres 0.5 and 1.5 from an output centre (input units) weigh 1 - d / 2 = 0.75, 2.5 weighs 0.25
    w = torch.tensor([[0.75, 0.75, 0.25, 0.0], [0.0, 0.25, 0.75, 0.75]]) / 1.75
    x = torch.arange(2 * 16.0).view(1, 2, 4, 4)
    assert torch.allclose(resize(x, (2, 2))[0], w @ x[0] @ w.T, atol=1e-5)
    assert resize(x, (4, 4)) is x  # frames of the size asked for are taken as they are


def test_random_crop_takes_one_window_per_image():
    torch.manual_seed(0)
    x = torch.arange(64 * 2 * 6 * 6, dtype=torch.float32).view(64, 2, 6, 6)
    out = crop(x, (3, 4), random=True)
    assert out.shape == (64, 2, 3, 4)
    offsets = set()
    for i in range(64):  # each output is the input's window at the offset of its top-left pixel, every channel
        top, left = divmod(int(out[i, 0, 0, 0] - x[i, 0, 0, 0]), 6)
        assert torch.equal(out[i], x[i, :, top:top + 3, left:left + 4])
        offsets.add((top, left))
    assert len(offsets) >= 8  # 4 x 3 possible offsets: the images do not share one


def test_image_encoder_crops_randomly_in_training_only():
    torch.manual_seed(0)
    enc = ImageEncoder(IMG, backbone="small_conv", feature_dim=8, crop_shape=(20, 20), crop_is_random=True,
                       pooling="spatial_softmax", num_keypoints=4)
    x = torch.rand(4, *IMG)
    enc.train()
    assert not torch.equal(enc(x), enc(x))
    enc.eval()
    first = enc(x)
    assert torch.equal(first, enc(x))
    assert torch.equal(first, enc.out(enc.pool(enc.backbone(x[:, :, 2:22, 2:22]))))  # the centre crop
    assert not torch.equal(first[0], first[1])  # and the features depend on the frame


# ---- encoder shapes, gradients, weights -----------------------------------------------------------
@pytest.mark.parametrize("separate", [False, True])
@pytest.mark.parametrize("pooling", ["spatial_softmax", "mean"])
def test_camera_encoder_shapes_and_gradients(separate, pooling):
    features = {"observation.state": PolicyFeature(FeatureType.STATE, (S,)),
                "observation.images.a": PolicyFeature(FeatureType.VISUAL, IMG),
                "observation.images.b": PolicyFeature(FeatureType.VISUAL, IMG)}
    cfg = small_config(input_features=features, crop_shape=None, vision_feature_dim=8, image_pooling=pooling,
                       spatial_softmax_num_keypoints=4, separate_camera_encoders=separate)
    enc = CameraEncoder(cfg)
    batch = {k: torch.rand(3, 5, *IMG) for k in ("observation.images.a", "observation.images.b")}
    out = enc(batch, lead=(3, 5))
    assert out.shape == (3, 5, 16) and ((out > -1) & (out < 1)).all()  # tanh-bounded
    # camera a's features are the first 8: they do not move when only camera b's image changes
    changed = enc({**batch, "observation.images.b": torch.rand(3, 5, *IMG)}, lead=(3, 5))
    assert torch.equal(changed[..., :8], out[..., :8]) and not torch.equal(changed[..., 8:], out[..., 8:])
    out.square().sum().backward()
    backbones = list(enc.encoders.values()) if separate else [enc.encoder]
    convs = [m for b in backbones for m in b.backbone if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 4 * len(backbones)
    assert all(m.weight.grad is not None and m.weight.grad.abs().sum() > 0 for m in convs)
    with pytest.raises(ValueError, match=r"'observation.images.a' has shape \(3, 3, 24, 24\); GRALP expects \(3, 5"):
        enc({**batch, "observation.images.a": torch.rand(3, *IMG)}, lead=(3, 5))


def test_resnet18_loads_local_weights(tmp_path):
    import torchvision

    torch.manual_seed(3)
    reference = torchvision.models.resnet18(weights=None)
    path = tmp_path / "resnet18.pt"
    torch.save(reference.state_dict(), path)
    enc = ImageEncoder((3, 32, 32), backbone="resnet18", feature_dim=8, crop_shape=None, crop_is_random=False,
                       pooling="mean", num_keypoints=4, pretrained_backbone_weights=str(path), use_group_norm=False)
    assert torch.equal(enc.backbone[0].weight, reference.conv1.weight)
    assert enc(torch.rand(2, 3, 32, 32)).shape == (2, 8)
    with pytest.raises(FileNotFoundError, match="no file at .*missing.pt"):
        ImageEncoder((3, 32, 32), backbone="resnet18", feature_dim=8, crop_shape=None, crop_is_random=False,
                     pooling="mean", num_keypoints=4, pretrained_backbone_weights=str(tmp_path / "missing.pt"),
                     use_group_norm=False)
    grouped = ImageEncoder((3, 32, 32), backbone="resnet18", feature_dim=8, crop_shape=None, crop_is_random=False,
                           pooling="mean", num_keypoints=4)
    assert not any(isinstance(m, torch.nn.BatchNorm2d) for m in grouped.modules())


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"crop_shape": (30, 12)}, r"crop_shape \(30, 12\) does not fit in image feature 'observation.images.front'"),
        ({"vision_backbone": "vit"}, "vision_backbone must be one of"),
        ({"pretrained_backbone_weights": "w.pt"}, "None unless vision_backbone='resnet18'"),
        ({"vision_backbone": "resnet18", "pretrained_backbone_weights": "w.pt"}, "use_group_norm must be False"),
        ({"image_pooling": "max"}, "image_pooling must be one of"),
        ({"resize_shape": (16, 16)}, r"crop_shape must be None or within resize_shape \(16, 16\)"),
        ({"resize_shape": (16,)}, "resize_shape must be None or"),
    ],
)
def test_camera_settings_are_validated(overrides, message):
    with pytest.raises(ValueError, match=message):
        GralpPolicy(camera_config(**overrides))


def test_cameras_of_different_shapes_need_separate_encoders():
    cfg = camera_config()
    cfg.input_features["observation.images.wrist"] = PolicyFeature(FeatureType.VISUAL, (3, 28, 28))
    with pytest.raises(ValueError, match="separate_camera_encoders=true"):
        GralpPolicy(cfg)
    cfg.separate_camera_encoders = True
    assert GralpPolicy(cfg).state_dim == S + E + 16


# ---- GRALP with cameras --------------------------------------------------------------------------
def test_camera_features_join_the_state_every_module_reads():
    torch.manual_seed(0)
    policy = GralpPolicy(camera_config())
    assert policy.state_dim == S + E + 8
    policy.eval()
    o = {**obs(b=2), CAM: torch.rand(2, *IMG)}
    s = policy.acting_state(o)
    assert torch.equal(s[:, :S + E], torch.cat([o["observation.state"], o["observation.environment_state"]], -1))
    assert torch.equal(s[:, S + E:], policy.cameras(o, lead=(2,)))
    w = policy._window(with_images(make_batch(policy.config), 0))
    assert w.boundary.shape[-1] == S + E + 8 and w.seg_states.shape[-1] == S + E + 8


def test_camera_encoder_trains_in_stage1_and_is_frozen_in_stage2():
    torch.manual_seed(0)
    policy = GralpPolicy(camera_config(stage1_steps=2))
    groups = policy.get_optim_params()
    cam_params = {id(p) for p in policy.cameras.parameters()}
    assert cam_params <= {id(p) for p in groups[0]["params"]}  # the CDAE's group
    start = [p.detach().clone() for p in policy.cameras.parameters()]
    batches = [with_images(make_batch(policy.config, seed=i), i) for i in range(4)]
    infos = optimize(policy, batches[:2])
    after1 = [p.detach().clone() for p in policy.cameras.parameters()]
    assert all(not torch.equal(a, b) for a, b in zip(start, after1, strict=True))
    infos += optimize(policy, batches[2:])
    assert [i["stage"] for i in infos] == [1, 1, 2, 2]
    assert all(torch.equal(a, b) for a, b in zip(after1, policy.cameras.parameters(), strict=True))
    assert all(math.isfinite(i.get("stage1_loss", i.get("stage2_loss"))) for i in infos)


def test_camera_policy_acts_deterministically_on_the_centre_crop():
    torch.manual_seed(0)
    policy = GralpPolicy(camera_config())
    optimize(policy, [with_images(make_batch(policy.config, seed=i), i) for i in range(4)])
    policy.eval()
    frames = [{**obs(b=2, seed=k), CAM: torch.rand(2, *IMG, generator=torch.Generator().manual_seed(k))}
              for k in range(6)]
    # the camera features of an acting state: the centre 20 x 20 crop of the 24 x 24 frame, every call
    enc = policy.cameras.encoder
    by_hand = enc.out(enc.pool(enc.backbone(frames[0][CAM][:, :, 2:22, 2:22])))
    for _ in range(3):  # no reseeding between calls: a random crop would draw a new offset
        assert torch.equal(policy.acting_state(frames[0])[:, S + E:], by_hand)

    def roll():
        policy.reset()
        torch.manual_seed(5)  # CEM's draws
        return torch.stack([policy.select_action(f) for f in frames])

    assert torch.equal(roll(), roll())


def test_batch_norm_statistics_are_frozen_in_stage2():
    torch.manual_seed(0)
    policy = GralpPolicy(camera_config(vision_backbone="resnet18", use_group_norm=False, image_pooling="mean",
                                       stage1_steps=1))
    stats = [b for n, b in policy.cameras.named_buffers() if "running" in n]
    assert stats, "resnet18 without GroupNorm keeps its BatchNorm layers"
    batches = [with_images(make_batch(policy.config, seed=i), i) for i in range(3)]
    optimize(policy, batches[:1])  # stage 1 updates them
    after1 = [b.clone() for b in stats]
    optimize(policy, batches[1:])  # stage 2 does not
    assert all(torch.equal(a, b) for a, b in zip(after1, stats, strict=True))
    assert policy.cameras.training  # the policy's own mode is restored after each call


def test_bad_camera_frames_are_refused_with_the_key():
    policy = GralpPolicy(camera_config()).eval()
    o = obs(b=2)
    with pytest.raises(ValueError, match=r"'observation.images.front' has shape \(2, 24, 24, 3\); GRALP expects "
                                         r"\(2, 3, 24, 24\)"):
        policy.select_action({**o, CAM: torch.rand(2, 24, 24, 3)})
    with pytest.raises(ValueError, match=r"'observation.images.front' has shape \(2, 3, 30, 30\)"):
        policy.select_action({**o, CAM: torch.rand(2, 3, 30, 30)})
    with pytest.raises(ValueError, match="'observation.images.front' has dtype torch.uint8; GRALP expects float"):
        policy.select_action({**o, CAM: torch.zeros(2, *IMG, dtype=torch.uint8)})


def test_resize_shape_takes_env_frames_of_another_size():
    """LeRobot's metaworld env renders 480x480 and the dataset stores smaller frames: with resize_shape the encoder
    resizes every frame (training and acting) before the crop; without it the other size is refused."""
    torch.manual_seed(0)
    policy = GralpPolicy(camera_config(resize_shape=(24, 24))).eval()
    big = torch.rand(2, 3, 48, 48, generator=torch.Generator().manual_seed(1))
    o = obs(b=2)
    assert torch.equal(policy.acting_state({**o, CAM: big}), policy.acting_state({**o, CAM: resize(big, (24, 24))}))
    assert not torch.equal(policy.acting_state({**o, CAM: big}),
                           policy.acting_state({**o, CAM: big[:, :, ::2, ::2].contiguous()}))
    with pytest.raises(ValueError, match=r"has shape \(2, 1, 48, 48\); GRALP expects \(2, 3, 24, 24\) .*the C it "):
        policy.select_action({**o, CAM: big[:, :1]})
    without = GralpPolicy(camera_config()).eval()
    with pytest.raises(ValueError, match="resize_shape resizes other frames"):
        without.select_action({**o, CAM: big})
    # a dataset of 48x48 frames trains on frames resized to 24x24: the 20x20 crop fits the resized frame
    cfg = camera_config(resize_shape=(24, 24))
    cfg.input_features[CAM] = PolicyFeature(FeatureType.VISUAL, (3, 48, 48))
    assert GralpPolicy(cfg).cameras.encoder.crop_shape == (20, 20)


def test_checkpoint_loads_without_the_pretrained_weights_file(tmp_path):
    import torchvision

    weights = tmp_path / "resnet18.pt"
    torch.save(torchvision.models.resnet18(weights=None).state_dict(), weights)
    cfg = camera_config(vision_backbone="resnet18", use_group_norm=False, image_pooling="mean",
                        pretrained_backbone_weights=str(weights))
    policy = GralpPolicy(cfg)
    policy.save_pretrained(tmp_path / "ckpt")
    weights.unlink()
    loaded = GralpPolicy.from_pretrained(tmp_path / "ckpt")
    assert loaded.config.pretrained_backbone_weights is None
    for (name, a), b in zip(policy.state_dict().items(), loaded.state_dict().values(), strict=True):
        assert torch.equal(a, b), name


def test_in_process_windows_refuse_cameras_and_skip_ignored_ones():
    from types import SimpleNamespace

    from lerobot_gralp.windows import policy_delta_indices

    features = {"observation.state": {"dtype": "float32"}, CAM: {"dtype": "video"}, "action": {"dtype": "float32"}}
    dataset = SimpleNamespace(repo_id="local/cams", meta=SimpleNamespace(features=features))
    with pytest.raises(ValueError, match="local/cams: camera 'observation.images.front'.*lerobot-train"):
        policy_delta_indices(camera_config(), dataset)
    indices = policy_delta_indices(camera_config(ignore_image_features=True), dataset)
    assert sorted(indices) == ["action", "observation.state"]


# ---- state-only: exactly as before ---------------------------------------------------------------
#: float.hex of the losses and of the sum of the actions of the run in ``_state_only_run``, computed with the code
#: before cameras existed (commit 5137e27), one CPU thread.
BEFORE_CAMERAS = {"losses": ["0x1.a34e860000000p+0", "0x1.a21d840000000p+0", "0x1.8135340000000p+4",
                             "0x1.10e5d60000000p+5"], "actions_sum": "0x1.5da1440000000p+1"}


def _state_only_run(config, image_batches: bool) -> tuple[list[float], torch.Tensor]:
    threads = torch.get_num_threads()
    torch.set_num_threads(1)  # a multi-threaded reduction may round differently
    try:
        torch.manual_seed(0)
        policy = GralpPolicy(config)
        batches = [make_batch(policy.config, seed=i) for i in range(4)]
        if image_batches:
            batches = [with_images(b, i) for i, b in enumerate(batches)]
        infos = optimize(policy, batches)
        policy.eval()
        policy.reset()
        torch.manual_seed(1)
        frames = [obs(seed=k) for k in range(5)]
        if image_batches:
            g = torch.Generator().manual_seed(2)  # not the global RNG, which CEM draws from
            frames = [{**f, CAM: torch.rand(2, *IMG, generator=g)} for f in frames]
        actions = torch.stack([policy.select_action(f) for f in frames])
    finally:
        torch.set_num_threads(threads)
    return [i.get("stage1_loss", i.get("stage2_loss")) for i in infos], actions


def test_state_only_policy_trains_and_acts_as_before_cameras():
    losses, actions = _state_only_run(small_config(stage1_steps=2, stage2_steps=2), image_batches=False)
    expected = [float.fromhex(h) for h in BEFORE_CAMERAS["losses"]]
    # bit for bit on this project's machines; the tolerance only allows another CPU's rounding
    assert losses == pytest.approx(expected, rel=1e-6, abs=0)
    assert actions.sum().item() == pytest.approx(float.fromhex(BEFORE_CAMERAS["actions_sum"]), rel=1e-6)


def test_ignored_cameras_leave_the_state_only_policy_bit_for_bit():
    plain = _state_only_run(small_config(stage1_steps=2, stage2_steps=2), image_batches=False)
    ignored = _state_only_run(camera_config(ignore_image_features=True), image_batches=True)
    assert plain[0] == ignored[0]
    assert torch.equal(plain[1], ignored[1])


# ---- end to end: lerobot-train and lerobot-eval on RoboSuite from pixels -------------------------------
@pytest.mark.slow
def test_lerobot_train_and_eval_with_a_camera(tmp_path):
    """A tiny camera checkpoint: collected with --images, trained by lerobot-train, evaluated by lerobot-eval on
    RoboSuite with obs_type=state+pixels for one episode (writes eval_info.json)."""
    env = subprocess_env()
    bin_dir = f"{sys.executable.rsplit('/', 1)[0]}"
    data, out, ev = tmp_path / "lift_img", tmp_path / "train", tmp_path / "eval"

    def run(cmd):
        proc = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=900, cwd=REPO_ROOT)
        assert proc.returncode == 0, f"{cmd[0]} failed:\n{(proc.stdout + proc.stderr)[-4000:]}"
        return proc.stdout + proc.stderr

    run([f"{bin_dir}/gralp-collect", "robosuite", "--task", "Lift", "--episodes", "2", "--images",
         "--root", str(data), "--repo-id", "local/lift_img"])
    log = run([f"{bin_dir}/lerobot-train", "--dataset.repo_id=local/lift_img", f"--dataset.root={data}",
               "--policy.type=gralp", "--policy.device=cpu", "--policy.push_to_hub=false", "--wandb.enable=false",
               "--steps=4", "--policy.stage1_steps=2", "--policy.stage2_steps=2", "--batch_size=4", "--num_workers=0",
               "--save_freq=4", "--log_freq=1", f"--output_dir={out}", "--policy.horizon=4",
               "--policy.planner_context=2"])
    assert "stage:2.000" in log
    run([f"{bin_dir}/lerobot-eval", f"--policy.path={out}/checkpoints/000004/pretrained_model",
         "--env.type=robosuite", "--env.task=Lift", "--env.obs_type=state+pixels", "--env.episode_length=16",
         "--eval.n_episodes=1", "--eval.batch_size=1", "--policy.device=cpu", f"--output_dir={ev}"])
    assert (ev / "eval_info.json").is_file()
