"""FGF-Net's blocks against plain references: sparse convolution vs a dense conv3d, EdgeConv vs a loop over edges,
efficient attention vs its formula with the N x N map written out, the frequency-guided fusion vs a per-point loop
with scipy's DCT; and the model: parameter count, the ablation switch, FPS prefixes, a real KITTI scan."""

from __future__ import annotations

import numpy as np
import pytest
import scipy.fft
import torch
from torch.nn import functional as F  # noqa: N812 (the usual name)

from lpr_core.errors import ConfigError
from lpr_core.models.fgf_net import FGFNet, FGFNetParams, FrequencyGuidedFusion
from lpr_core.nn.attention import EfficientAttention
from lpr_core.nn.edgeconv import EdgeConv
from lpr_core.nn.neighbors import knn
from lpr_core.nn.sampling import fps_order
from lpr_core.nn.sparse_conv import SparseConv3d, kernel_map, kernel_offsets, voxelize
from lpr_core.preprocess import PreprocessConfig, turned_about_sensor

GRID = 16  # dense reference grid edge; sparse coordinates span [-8, 8)
SHARED_PREPROCESSING = PreprocessConfig(min_range_m=1.0, max_range_m=50.0, ground_removal="ransac", ground_distance_m=0.25,
                                        voxel_size_m=0.25, sampling="random", num_points=4096, normalize=True, seed=0)


def random_voxels(seed: int, occupancy: float = 0.15, channels: int = 4):
    """Two clouds of points, one per occupied cell of a random 16^3 grid (cells [-8, 8)), and random voxel features."""
    g = torch.Generator().manual_seed(seed)
    occupied = torch.rand(2, GRID, GRID, GRID, generator=g) < occupancy
    b, x, y, z = occupied.nonzero(as_tuple=True)
    cells = torch.stack([x, y, z], -1).double() - GRID // 2 + 0.3  # inside each cell, negative coordinates included
    clouds = [cells[b == i] for i in range(2)]
    n = max(len(c) for c in clouds)
    points = torch.stack([torch.cat([c, c[:1].repeat(n - len(c), 1)]) for c in clouds])  # pad by repeating a point
    voxels, _ = voxelize(points, 1.0)
    return voxels.with_feats(torch.randn(len(voxels.keys), channels, generator=g, dtype=torch.float64))


def dense_grid(coords: torch.Tensor, feats: torch.Tensor, stride: int) -> torch.Tensor:
    """(2, C, G/stride, ...) dense tensor holding the voxel features at their (shifted, strided) cells."""
    size = GRID // stride
    out = torch.zeros(2, feats.shape[1], size, size, size, dtype=feats.dtype)
    c = coords.clone()
    c[:, 1:] = (c[:, 1:] + GRID // 2) // stride
    out[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]] = feats
    return out


def at_voxels(dense: torch.Tensor, coords: torch.Tensor, stride: int) -> torch.Tensor:
    """Rows of a dense output at the sparse output coordinates (tensor stride `stride`)."""
    c = coords.clone()
    c[:, 1:] = (c[:, 1:] + GRID // 2) // stride
    return dense[c[:, 0], :, c[:, 1], c[:, 2], c[:, 3]]


def dense_weight(conv: SparseConv3d) -> torch.Tensor:
    k = conv.kernel_size
    return conv.weight.reshape(k, k, k, conv.in_channels, conv.out_channels).permute(4, 3, 0, 1, 2)


@pytest.mark.parametrize("method", ["table", "search"])
@pytest.mark.parametrize(("kernel_size", "stride"), [(3, 1), (5, 1), (3, 2), (5, 2)])
def test_sparse_conv_equals_a_dense_conv3d_at_the_occupied_voxels(method, kernel_size, stride):
    voxels = random_voxels(seed=kernel_size * 10 + stride)
    conv = SparseConv3d(4, 5, kernel_size, stride, kernel_map_method=method).double()
    out = conv(voxels)
    dense = F.conv3d(dense_grid(voxels.coords, voxels.feats, 1), dense_weight(conv), stride=stride, padding=kernel_size // 2)
    outputs = {(b, *(v // stride * stride for v in c)) for b, *c in voxels.coords.tolist()}  # MinkowskiEngine's rule
    assert out.stride == stride and {tuple(c) for c in out.coords.tolist()} == outputs and len(out.coords) == len(outputs)
    torch.testing.assert_close(out.feats, at_voxels(dense, out.coords, stride))


@pytest.mark.parametrize("method", ["table", "search"])
def test_strided_sparse_convs_chain_like_dense_ones_and_backpropagate_alike(method):
    voxels = random_voxels(seed=7)
    first = SparseConv3d(4, 5, 3, 2, kernel_map_method=method).double()
    second = SparseConv3d(5, 3, 3, 2, kernel_map_method=method).double()
    feats = voxels.feats.clone().requires_grad_(True)
    out = second(first(voxels.with_feats(feats)))
    assert out.stride == 4
    dense_in = dense_grid(voxels.coords, voxels.feats, 1).requires_grad_(True)
    middle = F.conv3d(dense_in, dense_weight(first), stride=2, padding=1)
    # the dense chain must only see the sparse conv's outputs: zero the cells that hold no strided voxel
    mask = torch.zeros_like(middle[:, :1])
    mask_coords = first(voxels).coords
    mask[mask_coords[:, 0], 0, *((mask_coords[:, 1:] + GRID // 2) // 2).T] = 1
    dense_out = F.conv3d(middle * mask, dense_weight(second), stride=2, padding=1)
    expected = at_voxels(dense_out, out.coords, 4)
    torch.testing.assert_close(out.feats, expected)
    weights = torch.randn_like(expected)
    (out.feats * weights).sum().backward()
    (expected * weights).sum().backward()
    torch.testing.assert_close(feats.grad, at_voxels(dense_in.grad, voxels.coords, 1))


def test_kernel_map_matches_a_dictionary_of_coordinates():
    voxels = random_voxels(seed=3, occupancy=0.3)
    where = {tuple(c): i for i, c in enumerate(voxels.coords.tolist())}
    offsets = kernel_offsets(5).tolist()
    for method in ("table", "search"):
        rows = kernel_map(voxels, voxels.coords, voxels.keys, 5, method)
        expected = [[where.get((c[0], c[1] + o[0], c[2] + o[1], c[3] + o[2]), len(where)) for o in offsets]
                    for c in voxels.coords.tolist()]
        assert rows.tolist() == expected, method


def test_voxelize_is_independent_of_point_order_and_maps_points_to_their_voxels():
    g = torch.Generator().manual_seed(0)
    points = torch.rand(2, 500, 3, generator=g) * 2 - 1
    voxels, index = voxelize(points, 0.1)
    cells = torch.floor(points / 0.1).long()
    assert torch.equal(voxels.coords[index.view(-1), 1:], cells.view(-1, 3))
    assert torch.equal(voxels.coords[index.view(-1), 0], torch.arange(2).repeat_interleave(500))
    expected = {tuple(c) for c in torch.cat([torch.arange(2).repeat_interleave(500)[:, None], cells.view(-1, 3)], 1).tolist()}
    assert {tuple(c) for c in voxels.coords.tolist()} == expected and len(voxels.coords) == len(expected)
    shuffled, _ = voxelize(points[:, torch.randperm(500, generator=g)], 0.1)
    assert torch.equal(shuffled.coords, voxels.coords)
    with pytest.raises(ConfigError, match="quantise outside"):
        voxelize(points * 1e4, 0.01)


def edgeconv_loop(conv: EdgeConv, feats: torch.Tensor, idx: torch.Tensor) -> torch.Tensor:
    """EdgeConv written out: the edge features [x_i, x_j - x_i], the 1x1 conv, BN (batch statistics in training),
    LeakyReLU, and the max over j, one edge at a time."""
    B, C, _ = feats.shape
    M, K = idx.shape[1:]
    w = conv.conv.weight.view(conv.out_channels, 2 * C)
    edges = torch.zeros(B, conv.out_channels, M, K, dtype=feats.dtype)
    for b in range(B):
        for i in range(M):
            for j in range(K):
                x_i, x_j = feats[b, :, i], feats[b, :, idx[b, i, j]]
                edges[b, :, i, j] = w @ torch.cat([x_i, x_j - x_i])
    bn = conv.bn
    if conv.training:
        mean, var = edges.mean(dim=(0, 2, 3)), edges.var(dim=(0, 2, 3), unbiased=False)
    else:
        mean, var = bn.running_mean, bn.running_var
    y = (edges - mean.view(1, -1, 1, 1)) / torch.sqrt(var.view(1, -1, 1, 1) + bn.eps)
    y = y * bn.weight.view(1, -1, 1, 1) + bn.bias.view(1, -1, 1, 1)
    return F.leaky_relu(y, conv.negative_slope).amax(dim=-1)


@pytest.mark.parametrize("chunk_values", [None, 50])
def test_edgeconv_equals_the_loop_over_edges_in_training_and_eval(chunk_values, monkeypatch):
    if chunk_values:  # eval gathers a few queries at a time
        monkeypatch.setattr("lpr_core.nn.edgeconv.CHUNK_VALUES", chunk_values)
    g = torch.Generator().manual_seed(1)
    feats = torch.randn(2, 3, 20, generator=g, dtype=torch.float64)
    idx = torch.randint(0, 20, (2, 12, 5), generator=g)
    conv = EdgeConv(3, 6).double()
    with torch.no_grad():
        conv.bn.weight.copy_(torch.tensor([1.0, -0.5, 2.0, 0.3, -1.0, 1.5]))  # negative scales: the min branch
        conv.bn.bias.normal_(generator=g)
    conv.train()
    torch.testing.assert_close(conv(feats, idx), edgeconv_loop(conv, feats, idx))
    conv.eval()
    with torch.no_grad():
        conv.bn.running_mean.normal_(generator=g)
        conv.bn.running_var.uniform_(0.5, 2.0, generator=g)
    torch.testing.assert_close(conv(feats, idx), edgeconv_loop(conv, feats, idx))
    with torch.no_grad():
        conv.bn.weight.abs_()  # all scales positive: the single-reduction branch
    torch.testing.assert_close(conv(feats, idx), edgeconv_loop(conv, feats, idx))


def test_efficient_attention_equals_its_formula_with_the_attention_map_written_out():
    g = torch.Generator().manual_seed(2)
    x = torch.randn(2, 8, 30, generator=g, dtype=torch.float64)
    attention = EfficientAttention(8, heads=2).double()
    out = attention(x)
    q, k, v = attention.queries(x), attention.keys(x), attention.values(x)
    heads = []
    for h in range(2):
        rows = slice(4 * h, 4 * h + 4)
        q_hat = q[:, rows].softmax(dim=1)  # each point's query over the head's channels
        k_hat = k[:, rows].softmax(dim=2)  # each key channel over the points
        attention_map = torch.einsum("bcm,bcn->bmn", k_hat, q_hat)  # (N x N): what point n takes from point m
        heads.append(torch.einsum("bvm,bmn->bvn", v[:, rows], attention_map))
    torch.testing.assert_close(out, attention.reprojection(torch.cat(heads, dim=1)))


@pytest.mark.parametrize("chunked", [False, True])
def test_frequency_guided_fusion_follows_equations_1_to_9_point_by_point(chunked, monkeypatch):
    if chunked:  # a few points at a time
        monkeypatch.setattr("lpr_core.models.fgf_net.CHUNK_VALUES", 1)
        monkeypatch.setattr("lpr_core.models.fgf_net.MIN_CHUNK_POINTS", 5)
    g = torch.Generator().manual_seed(4)
    B, C, N, K, L = 2, 5, 12, 8, 3
    f_p = torch.randn(B, C, N, generator=g, dtype=torch.float64)
    f_v = torch.randn(B, C, N, generator=g, dtype=torch.float64)
    idx = torch.randint(0, N, (B, N, K), generator=g)
    fusion = FrequencyGuidedFusion(C, L).double()
    out = fusion(f_p, f_v, idx).detach().numpy()
    w_h, b_h = fusion.high_gate.weight[..., 0].detach().numpy(), fusion.high_gate.bias.detach().numpy()
    w_l, b_l = fusion.low_gate.weight[..., 0].detach().numpy(), fusion.low_gate.bias.detach().numpy()
    fp, fv = f_p.numpy(), f_v.numpy()
    for b in range(B):
        for n in range(N):
            z = scipy.fft.dct(fp[b][:, idx[b, n].numpy()], type=2, norm="ortho", axis=1)  # eq. 1: (C, K)
            z_low, z_high = z[:, :L], z[:, L:]  # eq. 2-3
            e_high, e_low = np.abs(z_high).mean(), np.abs(z_low).mean()  # eq. 4
            g_high = 1 / (1 + np.exp(-(w_h @ np.append(fv[b, :, n], e_high) + b_h)))  # eq. 5
            g_low = 1 / (1 + np.exp(-(w_l @ np.append(fv[b, :, n], e_low) + b_l)))  # eq. 7
            f_p_high = fp[b, :, n] + (g_high[:, None] * z_high).mean(axis=1)  # eq. 6
            f_v_low = fv[b, :, n] + (g_low[:, None] * z_low).mean(axis=1)  # eq. 8
            np.testing.assert_allclose(out[b, :, n], f_p_high + f_v_low, rtol=1e-10, atol=1e-12)  # eq. 9


def test_the_default_network_has_the_papers_size_and_the_sum_ablation_is_one_switch():
    model = FGFNet(FGFNetParams(), SHARED_PREPROCESSING)
    print(f"fgf_net parameters: {model.parameter_count:,} (paper: 0.22M)")
    assert 200_000 <= model.parameter_count <= 250_000
    assert all(stage.fusion is not None for stage in model.network.stages)
    ablation = FGFNet(FGFNetParams(fusion="sum"), SHARED_PREPROCESSING)
    assert all(stage.fusion is None for stage in ablation.network.stages)
    fgfm = sum(p.numel() for stage in model.network.stages for p in stage.fusion.parameters())
    assert model.parameter_count - ablation.parameter_count == fgfm > 0


def test_the_sum_ablation_adds_point_and_voxel_features():
    model = FGFNet(FGFNetParams(fusion="sum"), SHARED_PREPROCESSING)
    stage = model.network.stages[0].eval()
    seen = {}
    stage.transformer.register_forward_hook(lambda module, args, out: seen.setdefault("fused", args[0]))
    g = torch.Generator().manual_seed(5)
    xyz = torch.rand(1, 64, 3, generator=g) * 2 - 1
    voxels, _ = voxelize(xyz, 0.01)
    for conv in model.network.voxel_convs[: model.params.stage_voxel_levels[0] + 1]:
        voxels = conv.eval()(voxels)
    with torch.no_grad():
        stage(xyz, xyz.transpose(1, 2), voxels)
        idx = knn(xyz, xyz, model.params.k_neighbors, self_index=torch.arange(64)[None])
        expected = stage.point_conv(stage.edge(xyz.transpose(1, 2), idx)) + stage.ftu(voxels, xyz)
    torch.testing.assert_close(seen["fused"], expected)


@pytest.mark.parametrize("params", [
    {"low_frequency_bands": 32}, {"stage_points": [256, 1024]}, {"stage_channels": [64]}, {"attention_heads": 3},
    {"stage_voxel_levels": [1, 3]}, {"voxel_kernels": [5, 3]}, {"quantization_step": 0.0}, {"stage_points": [8192, 256]},
    {"voxel_kernels": [4, 3, 3]}, {"voxel_strides": [1, 3, 2]},
])
def test_inconsistent_parameters_are_refused_by_name(params):
    with pytest.raises(ConfigError, match="fgf_net"):
        FGFNetParams.from_dict("fgf_net", params)


def test_the_network_takes_each_scans_fps_order_first_and_its_turned_copy_keeps_it(real_data):
    from lpr_core.io.readers import read_kitti_bin

    model = FGFNet(FGFNetParams(), SHARED_PREPROCESSING)
    scan = read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")
    prepared = model.prepare(scan)
    points = model.to_tensors(model.views_of([prepared]))["points"][0].numpy()
    np.testing.assert_array_equal(points[:1024], prepared.points[fps_order(prepared.points, 1024)])
    assert sorted(map(tuple, points.tolist())) == sorted(map(tuple, prepared.points.tolist()))  # a permutation
    model.set_yaw_views(2)  # the turned copy is the ordered scan turned, row for row: one FPS per scan
    first, turned = model.views_of([prepared])
    np.testing.assert_array_equal(first.points, points)
    np.testing.assert_array_equal(turned.points, turned_about_sensor(first, np.pi).points)
    model.set_yaw_views(1)
    model.use_untrained_weights()
    torch.set_num_threads(2)
    descriptor = model.describe([prepared])
    assert descriptor.shape == (1, 256) and np.isfinite(descriptor).all()
    assert abs(float(np.linalg.norm(descriptor)) - 1.0) < 1e-5
