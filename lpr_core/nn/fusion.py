"""LiDAR-camera fusion blocks (MMDF): points to pixels of the model's input image, bilinear sampling of image
feature maps at those pixels, and the weighted point-image fusion of MMDF's Fig. 2.

Pixel convention (OpenCV, KITTI): integer coordinates are pixel centres, u right, v down; an image of width W
spans u in [-0.5, W - 0.5). Resizing an image from W to W' maps u to (u + 0.5) W'/W - 0.5, and grid_sample with
align_corners=False reads x = (2u + 1)/W - 1, so a point samples the same place of a feature map whatever its
resolution. Points that are not in view (behind the camera, outside the image) carry valid = False: their pixel
is set to (0, 0) and their sampled image feature to zero, so they contribute no image feature and never fail.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the usual name)

from lpr_core.camera import project
from lpr_core.errors import MessageFormatError
from lpr_core.nn.mlp import SharedMLP
from lpr_core.scan import CameraFrame

# ImageNet channel statistics: the usual normalisation of RGB input to a conv net (MMDF does not state one)
IMAGE_MEAN = (0.485, 0.456, 0.406)
IMAGE_STD = (0.229, 0.224, 0.225)


def rgb_array(image: np.ndarray) -> np.ndarray:
    """An H x W x 3 uint8 RGB view of a camera image (grey H x W and RGBA H x W x 4 are accepted and converted)."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise MessageFormatError(f"camera image must be uint8 RGB, got dtype {image.dtype}")
    if image.ndim == 2:
        image = image[:, :, None]
    if image.ndim != 3 or image.shape[2] not in (1, 3, 4) or image.shape[0] < 1 or image.shape[1] < 1:
        raise MessageFormatError(f"camera image must be H x W x 3 RGB, got shape {image.shape}")
    if image.shape[2] == 1:
        return np.repeat(image, 3, axis=2)
    return image[:, :, :3]


def resize_image(image: np.ndarray, size_hw: tuple[int, int]) -> torch.Tensor:
    """The camera image as a 3 x H x W uint8 tensor of the model's input size (bilinear with antialiasing when
    its size differs: an image of any size is resized, never refused)."""
    array = np.ascontiguousarray(rgb_array(image))
    if not array.flags.writeable:  # e.g. a decoded message buffer: torch wants memory it may write
        array = array.copy()
    rgb = torch.from_numpy(array).permute(2, 0, 1)  # channels-last memory: the fast uint8 path of interpolate
    if tuple(rgb.shape[1:]) != tuple(size_hw):
        rgb = F.interpolate(rgb[None], size=tuple(size_hw), mode="bilinear", antialias=True, align_corners=False)[0]
    return rgb.contiguous()


def normalize_image(images: torch.Tensor) -> torch.Tensor:
    """B x 3 x H x W uint8 RGB to float32 with ImageNet mean and standard deviation."""
    mean = torch.tensor(IMAGE_MEAN, dtype=torch.float32, device=images.device).view(1, 3, 1, 1)
    std = torch.tensor(IMAGE_STD, dtype=torch.float32, device=images.device).view(1, 3, 1, 1)
    return (images.float() / 255.0 - mean) / std


def project_to_input(points: np.ndarray, camera: CameraFrame, size_hw: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Pixel coordinates (N x 2 float32, u right, v down) of N x 3 LiDAR-frame points in metres in the camera
    image resized to size_hw (H, W), and which points are in view; points not in view get pixel (0, 0)."""
    uv, valid = project(points, camera)
    scale = np.array([size_hw[1] / camera.width, size_hw[0] / camera.height], dtype=np.float32)
    pixels = (uv + 0.5) * scale - 0.5
    pixels[~valid] = 0.0
    return pixels.astype(np.float32, copy=False), valid


def pixels_to_grid(pixels: torch.Tensor, size_hw: tuple[int, int]) -> torch.Tensor:
    """B x N x 2 pixel coordinates of an image of size (H, W) as a B x 1 x N x 2 grid_sample grid
    (align_corners=False): pixel centre u maps to (2u + 1)/W - 1."""
    height, width = size_hw
    scale = pixels.new_tensor([2.0 / width, 2.0 / height])
    return ((pixels + 0.5) * scale - 1.0).unsqueeze(1)


def sample_image_features(feature_map: torch.Tensor, pixels: torch.Tensor, valid: torch.Tensor,
                          size_hw: tuple[int, int] | None = None) -> torch.Tensor:
    """Point-wise image features F_IP (B x C x N): the B x C x H' x W' feature map bilinearly interpolated at the
    B x N x 2 pixels (coordinates of an image of size_hw, default the map's own size), zero where valid (B x N)
    is False or the pixel is not finite, and zero padding beyond the image border."""
    size_hw = tuple(feature_map.shape[-2:]) if size_hw is None else size_hw
    usable = valid & torch.isfinite(pixels).all(dim=-1)
    safe = torch.where(usable.unsqueeze(-1), pixels, torch.zeros_like(pixels))
    grid = pixels_to_grid(safe.to(feature_map.dtype), size_hw)
    sampled = F.grid_sample(feature_map, grid, mode="bilinear", padding_mode="zeros", align_corners=False)
    return sampled[:, :, 0, :] * usable.unsqueeze(1).to(feature_map.dtype)


class PointImageFusion(nn.Module):
    """MMDF's fusion module: weight map w = sigmoid(mu F_P + nu F_IP) (one value per point), then
    F_LI = F_P || w F_IP, convolved (1x1 conv + BN + ReLU) to out_channels, or returned as the concatenation
    when out_channels is None (the last fusion, whose output goes to NetVLAD)."""

    def __init__(self, point_channels: int, image_channels: int, out_channels: int | None) -> None:
        super().__init__()
        self.point_fc = nn.Conv1d(point_channels, 1, 1)  # mu (its bias is the only one: nu needs none)
        self.image_fc = nn.Conv1d(image_channels, 1, 1, bias=False)  # nu
        self.fuse = None if out_channels is None else SharedMLP([point_channels + image_channels, out_channels])
        self.out_channels = point_channels + image_channels if out_channels is None else out_channels

    def weight_map(self, point_feats: torch.Tensor, image_feats: torch.Tensor) -> torch.Tensor:
        """w (B x 1 x N) of Eq. (2)."""
        return torch.sigmoid(self.point_fc(point_feats) + self.image_fc(image_feats))

    def forward(self, point_feats: torch.Tensor, image_feats: torch.Tensor) -> torch.Tensor:
        """B x Cp x N point features and B x Ci x N point-wise image features (zero for masked points) to
        B x out_channels x N fused features."""
        fused = torch.cat([point_feats, self.weight_map(point_feats, image_feats) * image_feats], dim=1)
        return fused if self.fuse is None else self.fuse(fused)
