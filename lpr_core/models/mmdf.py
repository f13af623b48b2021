"""MMDF (multi-modal deep feature; LiDAR + camera): PointNet features of the points in the camera's view, enhanced
at four widths by image features sampled at each point's pixel, aggregated by NetVLAD into a 128-d descriptor.

    points (B, N, 3) --input transform--> (B, 3, N)
    image (B, 3, H, W) --4 x [3x3 conv + BN + ReLU], constant resolution--> F_I^1..4
    for i in 1..4:  F_P^i = conv1x1+BN+ReLU(previous);  F_IP^i = F_I^i bilinearly sampled at the points' pixels
                    F_LI^i = F_P^i || w F_IP^i, w = sigmoid(mu F_P^i + nu F_IP^i)  (lpr_core.nn.fusion)
                    i < 4: conv1x1+BN+ReLU back to the width of F_P^i;  i = 4: the concatenation goes on
    (B, point_widths[-1] + image_widths[-1], N) --NetVLAD--> (B, descriptor_dim)

Descriptors are NOT L2-normalised: the paper trains a contrastive loss with margin 50 on the plain Euclidean
distance and calls two scans the same place below 25, so distances have that scale.

Inputs (to_tensors): the normalised points, the RGB image resized to image_height x image_width and normalised
with ImageNet statistics, each point's pixel in that image (projected from the metric points, scale/offset of
PreparedScan, with lpr_core.camera.project) and whether it is in view. Points not in view get no image feature.

Sizes: the paper's widths (64..512 for both branches), a 640 x 192 image and 64 clusters x 1024-d into 128 make
11.2M parameters (43 MB) and 194 GMAC per scan (190 of them in the image module); the CPU default
(config/mmdf.yaml: 320 x 96, widths 32..256 and 16..128, 32 clusters) has 1.87M parameters (7.2 MB) and 3.7 GMAC.
The paper's size is kept as config/mmdf_paper.yaml.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field, replace

import numpy as np
import torch
from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.nn.fusion import PointImageFusion, normalize_image, project_to_input, resize_image, sample_image_features
from lpr_core.nn.mlp import SharedMLP
from lpr_core.nn.pooling import NetVLAD
from lpr_core.preprocess import PreparedScan, PreprocessConfig, Preprocessor
from lpr_core.scan import Scan


@dataclass(frozen=True)
class MMDFParams(ModelParams):
    """Every architectural choice of MMDF; defaults are the CPU default ([P] paper, [R] reference, [C] chosen).
    Widths are lists, not tuples, so that they equal their JSON form in a checkpoint's sidecar."""

    input_points: int = 5000  # [P] 5000 random points inside the camera's view
    descriptor_dim: int = 128  # [P]
    image_height: int = 96  # [C] model input image; the paper's KITTI-like 640 x 192 [R] is 4x the pixels
    image_width: int = 320  # [C]
    # [C] PointNet stages F_P^1..4; paper 64, 128, 256, 512 [P]
    point_widths: list[int] = field(default_factory=lambda: [32, 64, 128, 256])
    # [C] 3x3 conv + BN + ReLU blocks F_I^1..4; paper 64, 128, 256, 512 [P]
    image_widths: list[int] = field(default_factory=lambda: [16, 32, 64, 128])
    input_transform: bool = True  # [P] PointNet's input transform (T-Net) on the points
    transform_widths: list[int] = field(default_factory=lambda: [64, 128, 256])  # [C] T-Net MLP; PointNet 64, 128, 1024 [R]
    transform_fc: list[int] = field(default_factory=lambda: [128, 64])  # [C] T-Net FC layers; PointNet's 512, 256 [R]
    clusters: int = 32  # [C] NetVLAD clusters; paper 64 [P] (with a 1024-d input that is 8.4M FC parameters)
    fc_rank: int = 0  # [C] NetVLAD FC as two factors of this rank (0: the full FC, as PointNetVLAD)
    gating: bool = True  # [R] PointNetVLAD's context gating after the NetVLAD FC

    def __post_init__(self) -> None:
        if len(self.point_widths) != len(self.image_widths) or not self.point_widths:
            raise ConfigError(f"mmdf.point_widths and mmdf.image_widths must have the same, non-zero length (one "
                              f"fusion per width), got {list(self.point_widths)} and {list(self.image_widths)}")
        sizes = {"input_points": self.input_points, "descriptor_dim": self.descriptor_dim, "image_height": self.image_height,
                 "image_width": self.image_width, "clusters": self.clusters}
        widths = {"point_widths": self.point_widths, "image_widths": self.image_widths,
                  "transform_widths": self.transform_widths, "transform_fc": self.transform_fc}
        bad = [f"{k}={v}" for k, v in sizes.items() if v < 1]
        bad += [f"{k}={list(v)}" for k, v in widths.items() if min(v, default=1) < 1]
        if self.input_transform and not self.transform_widths:
            bad.append("transform_widths=[] (needed by input_transform)")
        if self.fc_rank < 0:
            bad.append(f"fc_rank={self.fc_rank}")
        if bad:
            raise ConfigError(f"mmdf parameters must be positive: {', '.join(bad)}")


class InputTransform(nn.Module):
    """PointNet's T-Net: a 3x3 transform of the points predicted from them (shared MLP, max over points, FC),
    starting at the identity. (B, 3, N) -> (B, 3, 3)."""

    def __init__(self, widths: Sequence[int], fc: Sequence[int]) -> None:
        super().__init__()
        self.mlp = SharedMLP([3, *widths])
        layers: list[nn.Module] = []
        channels = widths[-1]
        for out in fc:
            layers += [nn.Linear(channels, out, bias=False), nn.BatchNorm1d(out), nn.ReLU()]
            channels = out
        self.fc = nn.Sequential(*layers)
        self.out = nn.Linear(channels, 9)
        nn.init.zeros_(self.out.weight)
        nn.init.zeros_(self.out.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        global_feature = self.mlp(x).amax(dim=2)
        eye = torch.eye(3, dtype=x.dtype, device=x.device)
        return self.out(self.fc(global_feature)).view(-1, 3, 3) + eye


class ConvBlock(nn.Module):
    """MMDF's image module block: 3x3 conv (stride 1, padding 1: the resolution stays) + BN + ReLU. In eval mode
    the BN is folded into the conv's weights and bias, which saves a pass over the feature map (same result)."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        if self.training:
            return torch.relu(self.bn(self.conv(x)))
        scale = self.bn.weight * torch.rsqrt(self.bn.running_var + self.bn.eps)
        bias = self.bn.bias - self.bn.running_mean * scale
        return torch.relu_(nn.functional.conv2d(x, self.conv.weight * scale.view(-1, 1, 1, 1), bias, padding=1))


class MMDFNetwork(nn.Module):
    """LiDAR module, image module, four fusions and NetVLAD; forward takes MMDF.to_tensors() output."""

    def __init__(self, p: MMDFParams) -> None:
        super().__init__()
        self.transform = InputTransform(p.transform_widths, p.transform_fc) if p.input_transform else None
        self.image_blocks = nn.ModuleList()
        self.point_stages = nn.ModuleList()
        self.fusions = nn.ModuleList()
        image_in, point_in = 3, 3
        last = len(p.point_widths) - 1
        for i, (cp, ci) in enumerate(zip(p.point_widths, p.image_widths, strict=True)):
            self.image_blocks.append(ConvBlock(image_in, ci))
            self.point_stages.append(SharedMLP([point_in, cp]))
            fusion = PointImageFusion(cp, ci, None if i == last else cp)
            self.fusions.append(fusion)
            image_in, point_in = ci, fusion.out_channels
        self.netvlad = NetVLAD(point_in, p.clusters, p.descriptor_dim, gating=p.gating, fc_rank=p.fc_rank or None)

    def forward(self, points: torch.Tensor, image: torch.Tensor, pixels: torch.Tensor, valid: torch.Tensor) -> torch.Tensor:
        """points (B, N, 3), image (B, 3, H, W) normalised, pixels (B, N, 2) in that image, valid (B, N) bool
        -> (B, descriptor_dim)."""
        if self.transform is not None:
            points = points @ self.transform(points.transpose(1, 2))
        x = points.transpose(1, 2)
        size_hw = (int(image.shape[-2]), int(image.shape[-1]))
        features = image.contiguous(memory_format=torch.channels_last)  # grid_sample reads channels-last maps ~5x faster
        for stage, block, fusion in zip(self.point_stages, self.image_blocks, self.fusions, strict=True):
            features = block(features)
            x = fusion(stage(x), sample_image_features(features, pixels, valid, size_hw))
        return self.netvlad(x)


class MMDF(TorchDescriptorModel):
    """MMDF on 5000 points inside the camera's view plus the scan's RGB image (needs_camera)."""

    name = "mmdf"
    Params = MMDFParams
    params: MMDFParams
    needs_camera = True

    def __init__(self, params: ModelParams, preprocessing: PreprocessConfig, device: str = "cpu") -> None:
        super().__init__(params, preprocessing, device)
        # a scan with no point in the camera's view is described from its whole cloud, every point masked
        self._uncropped = Preprocessor(replace(preprocessing, crop_to_camera=False))

    @classmethod
    def check_preprocessing(cls, params: ModelParams, p: PreprocessConfig) -> None:
        super().check_preprocessing(params, p)
        if not p.crop_to_camera:
            raise ConfigError("model mmdf takes the points inside the camera's view: set preprocessing.crop_to_camera: true")

    def build_network(self) -> nn.Module:
        return MMDFNetwork(self.params)

    @property
    def descriptor_dim(self) -> int:
        return self.params.descriptor_dim

    @property
    def input_size(self) -> tuple[int, int]:
        """(height, width) of the network's input image; camera images of another size are resized to it."""
        return self.params.image_height, self.params.image_width

    def prepare(self, scan: Scan) -> PreparedScan:
        if scan.camera is None:
            raise ConfigError(f"model {self.name} needs a camera image with every scan (this scan has none)")
        prepared = self.preprocessor(scan)
        if len(prepared.points) == 0 and len(scan.points):
            prepared = self._uncropped(scan)
        return prepared

    def to_tensors(self, batch: Sequence[PreparedScan]) -> dict[str, torch.Tensor]:
        """points (B, N, 3) as prepared, image (B, 3, H, W) resized and normalised, pixels (B, N, 2) of each point
        in that image (projected from the metric points), valid (B, N): in view."""
        points, images, pixels, valid = [], [], [], []
        for s in batch:
            if s.camera is None:
                raise ConfigError(f"model {self.name} needs a camera image with every scan (prepared scan at "
                                  f"stamp {s.stamp_ns} has none)")
            xyz = s.points if len(s.points) else np.zeros((self.params.input_points, 3), np.float32)  # empty scan
            metric = xyz * s.scale + (0.0 if s.offset is None else s.offset)
            uv, ok = project_to_input(metric, s.camera, self.input_size)
            if not len(s.points):
                ok[:] = False
            points.append(xyz.astype(np.float32, copy=False))
            pixels.append(uv)
            valid.append(ok)
            images.append(resize_image(s.camera.image, self.input_size))
        return {"points": torch.from_numpy(np.stack(points)), "image": normalize_image(torch.stack(images)),
                "pixels": torch.from_numpy(np.stack(pixels)), "valid": torch.from_numpy(np.stack(valid))}
