"""Shared (per-point) MLP: 1x1 convolutions with BatchNorm and an activation, over (B, C, N) or (B, C, M, K)."""

from __future__ import annotations

import itertools

from torch import nn

from lpr_core.errors import ConfigError
from lpr_core.nn.sampling import check_positive_int

ACTIVATIONS = {
    "relu": lambda: nn.ReLU(inplace=True),
    "leaky_relu": lambda: nn.LeakyReLU(0.2, inplace=True),  # DGCNN's slope
    "gelu": nn.GELU,
    "none": nn.Identity,
}


class SharedMLP(nn.Sequential):
    """channels [c0, c1, ..., cL]: L layers of 1x1 Conv1d (dim=1) or Conv2d (dim=2) + BN + activation. With
    last_act=False the last layer is a plain 1x1 conv with bias (no BN, no activation): a linear projection."""

    def __init__(self, channels: list[int], dim: int = 1, bn: bool = True, act: str = "relu", last_act: bool = True) -> None:
        if len(channels) < 2:
            raise ConfigError(f"SharedMLP needs at least input and output channels, got {channels}")
        for c in channels:
            check_positive_int(c, "SharedMLP channel count")
        if dim not in (1, 2):
            raise ConfigError(f"SharedMLP dim must be 1 (B, C, N) or 2 (B, C, M, K), got {dim}")
        if act not in ACTIVATIONS:
            raise ConfigError(f"SharedMLP activation must be one of {', '.join(ACTIVATIONS)}, got {act!r}")
        conv = nn.Conv1d if dim == 1 else nn.Conv2d
        norm = nn.BatchNorm1d if dim == 1 else nn.BatchNorm2d
        layers: list[nn.Module] = []
        for i, (c_in, c_out) in enumerate(itertools.pairwise(channels)):
            plain = not last_act and i == len(channels) - 2
            layers.append(conv(c_in, c_out, 1, bias=plain or not bn))
            if not plain:
                if bn:
                    layers.append(norm(c_out))
                layers.append(ACTIVATIONS[act]())
        super().__init__(*layers)
