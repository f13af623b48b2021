"""PTNet-PLT's shifted cube attention (Swin-style attention in 3D cubes) and learnable-token cross-attention.

Cube partition (a voxel hash, not a search): each point's cube is floor((xyz + shift) / size); the shifted
partition adds half a cube to every coordinate first, so its cubes straddle the regular ones [P Sec. III-B2].
Points are sorted by one int64 key (batch, cube), so each cube is a contiguous run; runs are padded into a few
buckets of equal capacity (the next power of two of their size, at least 8: at most 2x padding beyond 8), and attention runs per
bucket with a key mask: it never crosses a cube or a batch element. `max_points` > 0 splits cubes holding more
points than that into equal consecutive runs (in input order), bounding the quadratic cost of dense cubes near
the sensor [C]; 0 keeps every cube whole.

ShiftedCubeAttention = two pre-norm transformer blocks (multi-head self-attention inside cubes + FFN, each with a
residual): the first on the regular cubes, the second on the shifted ones (`shifted=False`: both regular, the
paper's "w/o shift" ablation). Each block can add a learned encoding of the point's offset from its cube's centre
(in cube units) to the attention input [C: the paper names no positional encoding].

TokenCrossAttention [P Sec. III-B2, R GroupViT AssignAttention]: T learnable tokens give the queries, the points
the keys and values; logits = q k^T / sqrt(C); each point is assigned to one token by a hard Gumbel-softmax over
the tokens (straight-through gradients) in training and by the argmax in eval (deterministic); each token merges
the values of its points, sum / (count + 1) [R GroupViT assign_eps 1: an empty token merges nothing], then
out = tokens + proj(merged), out = out + FFN(LN(out)).

Layouts: the public modules take channels-first point features (B, C, N) (the nn convention); CubeAttention,
the attention core, works on channels-last rows (B, N, C) as transformer code does.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import nn
from torch.nn import functional as F  # noqa: N812 (the usual name)

from lpr_core.errors import ConfigError
from lpr_core.nn.sampling import check_positive_int

KEY_LIMIT = 1 << 62  # (batch, cube) keys must fit an int64
MIN_CAPACITY = 8  # groups of up to 8 points share one bucket: fewer, larger attention calls (padding is cheap there)


@dataclass
class CubePartition:
    """Points (B, N) grouped into cubes (or runs of a split cube), ready for bucketed attention.

    buckets: per capacity c, (c, index (G, c) into the B*N flattened points, valid (G, c) bool); padded slots
    repeat the group's first point and are masked. slot (B*N,): where each point's row lies in the concatenation
    of the buckets' flattened (G*c) outputs. group (B, N): group id (distinct across the batch); cube (B, N): cube
    id before splitting. centre (B, N, 3): centre of each point's cube, in the input coordinates."""

    buckets: list[tuple[int, torch.Tensor, torch.Tensor]]
    slot: torch.Tensor
    group: torch.Tensor
    cube: torch.Tensor
    centre: torch.Tensor
    size: float
    shift: float

    @property
    def group_count(self) -> int:
        """How many groups (cubes, or runs of split cubes) the partition holds."""
        return int(self.group.max()) + 1 if self.group.numel() else 0


def cube_partition(xyz: torch.Tensor, size: float, shift: float = 0.0, max_points: int = 0) -> CubePartition:
    """Partition (B, N, 3) points into cubes of edge `size` after adding `shift` to every coordinate (the shifted
    partition uses size / 2); cubes of more than max_points points (> 0) are split into equal consecutive runs."""
    if xyz.dim() != 3 or xyz.shape[-1] != 3 or xyz.shape[1] == 0:
        raise ConfigError(f"cube_partition expects xyz (B, N, 3) with N >= 1, got {tuple(xyz.shape)}")
    if not size > 0:
        raise ConfigError(f"cube size must be positive, got {size}")
    if max_points < 0:
        raise ConfigError(f"max_points must be >= 0 (0: cubes are never split), got {max_points}")
    B, N, _ = xyz.shape
    device = xyz.device
    with torch.no_grad():
        pts = xyz.detach().to(torch.float64)
        if not bool(torch.isfinite(pts).all()):
            raise ConfigError("cube_partition: xyz contains NaN or infinite coordinates")
        cells = torch.floor((pts + shift) / size).to(torch.long)  # (B, N, 3)
        low, high = torch.aminmax(cells.reshape(-1, 3), dim=0)
        cells0 = cells - low
        extent = high - low + 1
        ex, ey, ez = extent.tolist()
        if B * ex * ey * ez >= KEY_LIMIT:
            raise ConfigError(f"cube_partition: {B} clouds of {ex} x {ey} x {ez} cubes of {size} overflow the int64 "
                              "cube key; use larger cubes")
        batch = torch.arange(B, device=device).view(B, 1)
        key = ((batch * ex + cells0[..., 0]) * ey + cells0[..., 1]) * ez + cells0[..., 2]
        key_sorted, order = torch.sort(key.reshape(-1), stable=True)  # each cube a contiguous run, input order inside
        total = B * N
        new_cube = torch.ones(total, dtype=torch.bool, device=device)
        new_cube[1:] = key_sorted[1:] != key_sorted[:-1]
        cube_sorted = torch.cumsum(new_cube.long(), 0) - 1  # cube id of each sorted point
        cube_counts = torch.bincount(cube_sorted)
        cube_starts = torch.cumsum(cube_counts, 0) - cube_counts
        position = torch.arange(total, device=device)
        rank = position - cube_starts[cube_sorted]  # rank inside the cube
        if max_points > 0:
            runs = (cube_counts + max_points - 1) // max_points  # runs per cube, of near-equal length
            run_length = (cube_counts + runs - 1) // runs
            first_run = torch.cumsum(runs, 0) - runs
            group_sorted = first_run[cube_sorted] + rank // run_length[cube_sorted]
        else:
            group_sorted = cube_sorted
        counts = torch.bincount(group_sorted)
        starts = torch.cumsum(counts, 0) - counts
        rank = position - starts[group_sorted]
        capacity = _next_power_of_two(counts)
        # groups ordered by capacity: each bucket is one contiguous stretch of a flat list of slots
        by_capacity = torch.sort(capacity, stable=True).indices
        cap_sorted = capacity[by_capacity]
        first_slot = torch.cumsum(cap_sorted, 0) - cap_sorted
        base = torch.empty_like(counts)  # first output row of each group in the bucket concatenation
        base[by_capacity] = first_slot
        slot_group = torch.repeat_interleave(by_capacity, cap_sorted)  # the group of each slot
        lane = torch.arange(len(slot_group), device=device) - base[slot_group]
        slot_valid = lane < counts[slot_group]
        slot_point = order[starts[slot_group] + torch.where(slot_valid, lane, torch.zeros_like(lane))]
        caps, groups_per_cap = torch.unique_consecutive(cap_sorted, return_counts=True)
        buckets = []
        offset = 0
        for cap, count in zip(caps.tolist(), groups_per_cap.tolist(), strict=True):
            stretch = slice(offset, offset + cap * count)
            buckets.append((int(cap), slot_point[stretch].view(count, cap), slot_valid[stretch].view(count, cap)))
            offset += cap * count
        slot = torch.empty(total, dtype=torch.long, device=device)
        slot[order] = base[group_sorted] + rank
        group = torch.empty(total, dtype=torch.long, device=device)
        group[order] = group_sorted
        cube = torch.empty(total, dtype=torch.long, device=device)
        cube[order] = cube_sorted
        centre = ((cells.to(xyz.dtype) + 0.5) * size - shift).to(xyz.dtype)
    return CubePartition(buckets, slot, group.view(B, N), cube.view(B, N), centre, float(size), float(shift))


def _next_power_of_two(counts: torch.Tensor) -> torch.Tensor:
    """The smallest power of two >= each count, at least MIN_CAPACITY (counts >= 1)."""
    return torch.pow(2, torch.ceil(torch.log2(counts.to(torch.float64)))).to(torch.long).clamp(min=MIN_CAPACITY)


class CubeAttention(nn.Module):
    """Multi-head self-attention restricted to the groups of a CubePartition: rows (B, N, C) -> (B, N, C)
    (projected by the output linear; the caller adds the residual)."""

    def __init__(self, channels: int, heads: int = 1) -> None:
        super().__init__()
        check_positive_int(channels, "channels")
        check_positive_int(heads, "heads")
        if channels % heads:
            raise ConfigError(f"cube attention: {heads} heads must divide {channels} channels")
        self.channels, self.heads = channels, heads
        self.qkv = nn.Linear(channels, 3 * channels)
        self.proj = nn.Linear(channels, channels)

    def forward(self, x: torch.Tensor, partition: CubePartition) -> torch.Tensor:
        B, N, C = x.shape
        if self.channels != C or partition.slot.numel() != B * N:
            raise ConfigError(f"cube attention expects rows (B, N, {self.channels}) matching its partition of "
                              f"{partition.slot.numel()} points, got {tuple(x.shape)}")
        h, d = self.heads, C // self.heads
        qkv = self.qkv(x).reshape(B * N, 3 * C)
        outputs = []
        for cap, index, valid in partition.buckets:
            G = index.shape[0]
            rows = qkv.index_select(0, index.reshape(-1)).view(G, cap, 3, h, d).permute(2, 0, 3, 1, 4)  # (3, G, h, cap, d)
            q, k, v = rows[0], rows[1], rows[2]
            scores = q @ k.transpose(-1, -2)  # (G, h, cap, cap)
            mask = torch.zeros(valid.shape, dtype=scores.dtype, device=scores.device).masked_fill_(~valid, float("-inf"))
            scores.mul_(d ** -0.5).add_(mask.view(G, 1, 1, cap))  # padded keys masked out
            attended = scores.softmax(-1) @ v  # every row has at least one valid key (the group's first point)
            outputs.append(attended.permute(0, 2, 1, 3).reshape(G * cap, C))
        out = torch.cat(outputs)[partition.slot]
        return self.proj(out.view(B, N, C))


class CubeTransformerBlock(nn.Module):
    """x + CubeAttention(LN(x) [+ PE(offset from the cube centre / size)]), then x + FFN(LN(x)), rows (B, N, C)."""

    def __init__(self, channels: int, heads: int, ffn_ratio: int = 2, position_encoding: bool = True) -> None:
        super().__init__()
        check_positive_int(ffn_ratio, "ffn_ratio")
        self.norm1 = nn.LayerNorm(channels)
        self.attention = CubeAttention(channels, heads)
        self.position = nn.Linear(3, channels) if position_encoding else None
        self.norm2 = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn_ratio * channels), nn.GELU(), nn.Linear(ffn_ratio * channels, channels))

    def forward(self, x: torch.Tensor, xyz: torch.Tensor, partition: CubePartition) -> torch.Tensor:
        h = self.norm1(x)
        if self.position is not None:
            h = h + self.position(((xyz - partition.centre) / partition.size).detach().to(h.dtype))
        x = x + self.attention(h, partition)
        return x + self.ffn(self.norm2(x))


class ShiftedCubeAttention(nn.Module):
    """The SCA self-attention module: a block on the regular cubes, then one on the cubes shifted by half a cube;
    forward(xyz (B, N, 3), feats (B, C, N)) -> (B, C, N)."""

    def __init__(self, channels: int, heads: int, cube_size: float, ffn_ratio: int = 2, max_points: int = 0,
                 shifted: bool = True, position_encoding: bool = True) -> None:
        super().__init__()
        if not cube_size > 0:
            raise ConfigError(f"cube_size must be positive, got {cube_size}")
        self.channels, self.cube_size, self.max_points, self.shifted = channels, float(cube_size), max_points, shifted
        self.blocks = nn.ModuleList(CubeTransformerBlock(channels, heads, ffn_ratio, position_encoding) for _ in range(2))

    def partitions(self, xyz: torch.Tensor) -> list[CubePartition]:
        """The regular partition and the shifted one (or the regular one twice when shifted is off)."""
        regular = cube_partition(xyz, self.cube_size, 0.0, self.max_points)
        if not self.shifted:
            return [regular, regular]
        return [regular, cube_partition(xyz, self.cube_size, self.cube_size / 2, self.max_points)]

    def forward(self, xyz: torch.Tensor, feats: torch.Tensor) -> torch.Tensor:
        if feats.dim() != 3 or feats.shape[1] != self.channels or feats.shape[2] != xyz.shape[1]:
            raise ConfigError(f"shifted cube attention expects feats (B, {self.channels}, N) for xyz {tuple(xyz.shape)}, "
                              f"got {tuple(feats.shape)}")
        x = feats.transpose(1, 2)
        for block, partition in zip(self.blocks, self.partitions(xyz), strict=True):
            x = block(x, xyz, partition)
        return x.transpose(1, 2).contiguous()


class TokenCrossAttention(nn.Module):
    """T learnable tokens aggregate the points assigned to them (hard Gumbel-softmax in training, argmax in eval):
    forward(feats (B, C, N)) -> tokens (B, T, C)."""

    def __init__(self, channels: int, tokens: int, tau: float = 1.0, ffn_ratio: int = 2) -> None:
        super().__init__()
        check_positive_int(channels, "channels")
        check_positive_int(tokens, "tokens")
        check_positive_int(ffn_ratio, "ffn_ratio")
        if not tau > 0:
            raise ConfigError(f"Gumbel-softmax temperature tau must be positive, got {tau}")
        self.channels, self.tau = channels, tau
        self.tokens = nn.Parameter(torch.randn(tokens, channels) * 0.02)  # [R GroupViT trunc_normal std 0.02]
        self.norm_tokens = nn.LayerNorm(channels)
        self.norm_points = nn.LayerNorm(channels)
        self.query = nn.Linear(channels, channels)
        self.key = nn.Linear(channels, channels)
        self.value = nn.Linear(channels, channels)
        self.proj = nn.Linear(channels, channels)
        self.norm_out = nn.LayerNorm(channels)
        self.ffn = nn.Sequential(nn.Linear(channels, ffn_ratio * channels), nn.GELU(), nn.Linear(ffn_ratio * channels, channels))

    def logits(self, normed: torch.Tensor) -> torch.Tensor:
        """(B, N, T) point-token similarities k q^T / sqrt(C), from layer-normed point rows (B, N, C)."""
        norm = self.norm_tokens  # functional: a Parameter passed into a module trips torch's module tracker (FLOP counts)
        q = self.query(F.layer_norm(self.tokens, norm.normalized_shape, norm.weight, norm.bias, norm.eps))  # (T, C)
        return (self.key(normed) @ q.T) * (self.channels ** -0.5)

    def assignment(self, logits: torch.Tensor) -> torch.Tensor:
        """(B, N, T) one-hot over the tokens per point: hard Gumbel-softmax (straight-through) in training, argmax in eval."""
        if self.training:
            return F.gumbel_softmax(logits, tau=self.tau, hard=True, dim=-1)
        return F.one_hot(logits.argmax(-1), logits.shape[-1]).to(logits.dtype)

    def forward(self, feats: torch.Tensor) -> torch.Tensor:
        if feats.dim() != 3 or feats.shape[1] != self.channels:
            raise ConfigError(f"token cross-attention expects feats (B, {self.channels}, N), got {tuple(feats.shape)}")
        normed = self.norm_points(feats.transpose(1, 2))  # (B, N, C)
        assign = self.assignment(self.logits(normed)).transpose(1, 2)  # (B, T, N)
        merged = (assign @ self.value(normed)) / (assign.sum(-1, keepdim=True) + 1.0)
        out = self.tokens + self.proj(merged)
        return out + self.ffn(self.norm_out(out))
