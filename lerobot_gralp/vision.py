"""Camera encoders: every ``observation.images.*`` frame becomes a feature vector that joins the state.

GRALP plans over one state vector s. With cameras, s is
``[observation.state, observation.environment_state, f(image_1), ..., f(image_K)]``, the same s for every
module that reads a state (the posterior's tokens, the prior, the decoder's FiLM input, the critics, the
planner), so all of them see the cameras through one representation. f is trained with the CDAE in stage 1
(the decoder must tell from the pixels where the object is to reconstruct the actions) and frozen with it in
stage 2, so the critics and the planner learn on a fixed state space, as they do without cameras.

f(x) = tanh(LayerNorm(Linear(pool(backbone(crop(resize(x))))))): LeRobot's choices where LeRobot has one
(torchvision ResNet-18 with GroupNorm, or a small conv net for CPUs; spatial softmax keypoints as in LeRobot's diffusion
policy, or mean pooling), and DrQ's bounded output (LayerNorm + tanh) so that the image features live on the
scale of the standardized state they are concatenated with. Random crops (one offset per image) augment
stage 1; stage 2 and acting take the centre crop.
"""

from __future__ import annotations

from pathlib import Path

import torch
from lerobot.policies.diffusion.modeling_diffusion import SpatialSoftmax
from torch import Tensor, nn

from .configuration_gralp import BACKBONES, POOLINGS


def small_conv_backbone(in_channels: int, channels: int = 32) -> nn.Sequential:
    """Four 3x3 convolutions of ``channels`` channels with padding 1, strides 2, 2, 2, 1 (a 76x76 crop -> a 10x10
    feature map for the keypoints): about 6.4M multiply-adds per frame, sized for training on a CPU (DrQ's encoder
    has the same width with one stride-2 layer and costs about five times as much)."""
    layers: list[nn.Module] = []
    for i, stride in enumerate((2, 2, 2, 1)):
        layers += [nn.Conv2d(in_channels if i == 0 else channels, channels, 3, stride=stride, padding=1), nn.ReLU()]
    return nn.Sequential(*layers)


def resnet18_backbone(weights_path: str | None, use_group_norm: bool) -> nn.Sequential:
    """torchvision's ResNet-18 up to its last feature map (as LeRobot's diffusion and ACT cut it), with weights
    from a local file (``torch.save`` of a torchvision ``resnet18`` state dict; nothing is downloaded)."""
    import torchvision

    model = torchvision.models.resnet18(weights=None)
    if weights_path is not None:
        path = Path(weights_path).expanduser()
        if not path.is_file():
            raise FileNotFoundError(f"GralpConfig.pretrained_backbone_weights: no file at {path}")
        state = torch.load(path, map_location="cpu", weights_only=True)
        try:
            model.load_state_dict(state)
        except RuntimeError as err:
            raise ValueError(f"GralpConfig.pretrained_backbone_weights: {path} is not a torchvision resnet18 "
                             f"state dict: {err}") from err
    backbone = nn.Sequential(*list(model.children())[:-2])
    if use_group_norm:
        _replace_batch_norm(backbone)
    return backbone


def _replace_batch_norm(module: nn.Module) -> None:
    """GroupNorm (16 channels per group) in place of every BatchNorm2d, as LeRobot's diffusion policy does: batch
    statistics would differ between training batches and acting at batch 1."""
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            setattr(module, name, nn.GroupNorm(child.num_features // 16, child.num_features))
        else:
            _replace_batch_norm(child)


def resize(images: Tensor, shape: tuple[int, int]) -> Tensor:
    """``images`` (N, C, H, W) resized to ``shape`` (bilinear, antialiased: torchvision's ``resize``, as LeRobot's
    diffusion policy resizes); frames already of that size are returned as they are. ``gralp-collect metaworld``
    stores its frames through this function, so a dataset's frames and the env's resized ones agree."""
    import torchvision.transforms.functional as tvf

    if tuple(images.shape[-2:]) == tuple(shape):
        return images
    return tvf.resize(images, list(shape), interpolation=tvf.InterpolationMode.BILINEAR, antialias=True)


def crop(images: Tensor, shape: tuple[int, int], random: bool) -> Tensor:
    """``images`` (N, C, H, W) cut to ``shape``: one uniform random offset per image, or the centre."""
    n, _, h, w = images.shape
    ch, cw = shape
    if (ch, cw) == (h, w):
        return images
    if not random:
        top, left = (h - ch) // 2, (w - cw) // 2
        return images[:, :, top:top + ch, left:left + cw]
    top = torch.randint(0, h - ch + 1, (n,), device=images.device)
    left = torch.randint(0, w - cw + 1, (n,), device=images.device)
    rows = (top[:, None] + torch.arange(ch, device=images.device))[:, :, None]  # (N, ch, 1)
    cols = (left[:, None] + torch.arange(cw, device=images.device))[:, None, :]  # (N, 1, cw)
    batch = torch.arange(n, device=images.device)[:, None, None]
    return images[batch, :, rows, cols].permute(0, 3, 1, 2)  # advanced indices first: (N, ch, cw, C)


class ImageEncoder(nn.Module):
    """One camera's frames (N, C, H, W) -> features (N, ``feature_dim``)."""

    def __init__(self, image_shape: tuple[int, int, int], *, backbone: str, feature_dim: int,
                 crop_shape: tuple[int, int] | None, crop_is_random: bool, pooling: str, num_keypoints: int,
                 pretrained_backbone_weights: str | None = None, use_group_norm: bool = True,
                 resize_shape: tuple[int, int] | None = None):
        super().__init__()
        channels, height, width = image_shape
        self.resize_shape = tuple(resize_shape) if resize_shape is not None else None
        if self.resize_shape is not None:
            height, width = self.resize_shape
        self.crop_shape = tuple(crop_shape) if crop_shape is not None else (height, width)
        self.crop_is_random = crop_is_random
        if backbone == "small_conv":
            self.backbone = small_conv_backbone(channels)
        elif backbone == "resnet18":
            self.backbone = resnet18_backbone(pretrained_backbone_weights, use_group_norm)
        else:
            raise ValueError(f"unknown vision backbone {backbone!r}; expected one of {BACKBONES}")
        with torch.no_grad():  # a dry run in eval mode: BatchNorm keeps its statistics
            fmap = self.backbone.eval()(torch.zeros(1, channels, *self.crop_shape)).shape[1:]
        self.backbone.train()
        if pooling == "spatial_softmax":
            if fmap[1] * fmap[2] < 4:
                raise ValueError(f"frames of {self.crop_shape} give a {fmap[1]}x{fmap[2]} {backbone} feature map, too "
                                 "small for spatial-softmax keypoints; use larger frames or crop_shape, or "
                                 "image_pooling='mean'")
            self.pool = nn.Sequential(SpatialSoftmax(tuple(fmap), num_kp=num_keypoints), nn.Flatten())
            pooled = 2 * num_keypoints
        elif pooling == "mean":
            self.pool = nn.Sequential(nn.AdaptiveAvgPool2d(1), nn.Flatten())
            pooled = fmap[0]
        else:
            raise ValueError(f"unknown image pooling {pooling!r}; expected one of {POOLINGS}")
        self.out = nn.Sequential(nn.Linear(pooled, feature_dim), nn.LayerNorm(feature_dim), nn.Tanh())

    def forward(self, images: Tensor) -> Tensor:
        x = resize(images, self.resize_shape) if self.resize_shape is not None else images
        x = crop(x, self.crop_shape, random=self.training and self.crop_is_random)
        return self.out(self.pool(self.backbone(x)))


def _module_name(key: str) -> str:
    """A module name for a camera key (``observation.images.front`` -> ``front``; module names have no dots)."""
    return key.removeprefix("observation.images.").replace(".", "_")


class CameraEncoder(nn.Module):
    """Every camera of a batch -> one feature vector per frame, the cameras' features side by side.

    ``forward`` takes the (normalized) batch and returns (*lead, ``feature_dim``), where ``lead`` is the batch's
    leading shape: (B,) at acting time, (B, W) for a training window. All frames of all cameras go through the
    backbone in one batched call per encoder (``shared``: one encoder for every camera, the cameras stacked along
    the batch; else one encoder per camera).
    """

    def __init__(self, config):
        super().__init__()
        self.keys = list(config.image_keys)
        self.shared = not config.separate_camera_encoders
        self.shapes = shapes = {k: tuple(config.input_features[k].shape) for k in self.keys}
        self.resizes = config.resize_shape is not None  # then frames of any height and width are taken

        def make(shape):
            return ImageEncoder(shape, backbone=config.vision_backbone, feature_dim=config.vision_feature_dim,
                                crop_shape=config.crop_shape, crop_is_random=config.crop_is_random,
                                pooling=config.image_pooling, num_keypoints=config.spatial_softmax_num_keypoints,
                                pretrained_backbone_weights=config.pretrained_backbone_weights,
                                use_group_norm=config.use_group_norm, resize_shape=config.resize_shape)

        if self.shared:
            self.encoder = make(shapes[self.keys[0]])
        else:
            self.encoders = nn.ModuleDict({_module_name(k): make(shapes[k]) for k in self.keys})
        self.feature_dim = config.vision_feature_dim * len(self.keys)

    def forward(self, batch: dict[str, Tensor], lead: tuple[int, ...]) -> Tensor:
        images = []
        for key in self.keys:
            if key not in batch:
                raise KeyError(f"GRALP needs '{key}' in the batch; got keys {sorted(batch)}")
            x = batch[key]
            want = (*lead, *self.shapes[key])
            got = tuple(x.shape)
            if self.resizes:  # any height and width: the encoder resizes them
                ok, trained = len(got) == len(want) and got[:-2] == want[:-2], "C it was trained on, any H, W"
            else:
                ok, trained = got == want, "C, H, W it was trained on; --policy.resize_shape resizes other frames"
            if not ok:
                raise ValueError(f"'{key}' has shape {got}; GRALP expects {want} (leading dims, then the {trained})")
            if not x.is_floating_point():
                raise ValueError(f"'{key}' has dtype {x.dtype}; GRALP expects float frames in [0, 1] (LeRobot's "
                                 "dataset and env processing give them)")
            images.append(x.reshape(-1, *x.shape[len(lead):]))
        if self.shared:
            n = images[0].shape[0]
            features = self.encoder(torch.cat(images)).split(n)
        else:
            features = [self.encoders[_module_name(k)](x) for k, x in zip(self.keys, images, strict=True)]
        return torch.cat(features, dim=-1).reshape(*lead, self.feature_dim)
