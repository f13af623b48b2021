"""MPOE-Net's own blocks against plain references: grouped offset attention against its formula written out with a
loop over groups, the (1,2) pair conv against conv2d, PointOE against a per-point loop (octants found by brute
force, the three pairwise merges x, then y, then z), and the network's stages, inputs and parameters."""

from __future__ import annotations

import math
from dataclasses import asdict, fields, replace

import numpy as np
import pytest
import torch

from lpr_core.config import load_detector_config, read_params_file
from lpr_core.errors import ConfigError
from lpr_core.models import load_model
from lpr_core.models.mpoe_net import MPOENet, MPOENetParams, MPOENetwork, PairConv, PointOE
from lpr_core.nn.offset_attention import GroupedOffsetAttention
from lpr_core.nn.sampling import fps_order
from lpr_core.preprocess import PreparedScan
from lpr_core.resources import config_dir

SMALL = MPOENetParams(input_points=256, stage_points=(128, 64, 32, 16), widths=(16, 16, 32, 32),
                      branch_widths=(8, 16, 16, 32), fp_widths=(8, 8, 16, 16), clusters=(4, 4, 4, 4),
                      vlad_dims=(8, 8, 8, 8), descriptor_dim=32)


def randomise_batch_norms(module: torch.nn.Module, seed: int = 0) -> None:
    """Give every BN non-trivial running statistics and affine weights, so eval-mode references must apply them."""
    g = torch.Generator().manual_seed(seed)
    for bn in module.modules():
        if isinstance(bn, torch.nn.modules.batchnorm._BatchNorm):
            n = bn.num_features
            bn.running_mean.copy_(torch.randn(n, generator=g) * 0.1)
            bn.running_var.copy_(torch.rand(n, generator=g) + 0.5)
            bn.weight.data.copy_(torch.rand(n, generator=g) + 0.5)
            bn.bias.data.copy_(torch.randn(n, generator=g) * 0.1)


def bn_eval(x: torch.Tensor, bn: torch.nn.Module) -> torch.Tensor:
    """Eval-mode batch norm over the last axis, written out."""
    return (x - bn.running_mean) / torch.sqrt(bn.running_var + bn.eps) * bn.weight + bn.bias


# --- grouped offset attention ---------------------------------------------------------------------------------------

def offset_attention_reference(att: GroupedOffsetAttention, feats: torch.Tensor) -> torch.Tensor:
    """The paper's formulas, one cloud at a time: Q_g, K_g from each group's own weights, W = sum_g Q_g K_g^T,
    A = softmax(W / sqrt(C)) V, out = ReLU(BN(W_t (A - F))) + F."""
    C, G = att.channels, att.groups
    step = C // G
    outs = []
    for f in feats:  # (C, N)
        x = f.T  # (N, C)
        W = torch.zeros(x.shape[0], x.shape[0], dtype=x.dtype)
        for g in range(G):
            rows = slice(g * step, (g + 1) * step)
            wq = att.q_conv.weight[rows, :, 0]  # (C/G, C/G): group g sees only its own input channels
            wk = att.k_conv.weight[rows, :, 0]
            Qg = x[:, rows] @ wq.T
            Kg = x[:, rows] @ wk.T
            W = W + Qg @ Kg.T
        V = x @ att.v_conv.weight[:, :, 0].T + att.v_conv.bias
        A = torch.softmax(W / math.sqrt(C), dim=1) @ V
        offset = (A - x) @ att.trans_conv.weight[:, :, 0].T
        outs.append((torch.relu(bn_eval(offset, att.trans_bn)) + x).T)
    return torch.stack(outs)


def test_grouped_offset_attention_equals_its_formula():
    torch.manual_seed(0)
    att = GroupedOffsetAttention(32, groups=8).double().eval()
    randomise_batch_norms(att)
    feats = torch.randn(2, 32, 50, dtype=torch.float64)
    with torch.no_grad():
        torch.testing.assert_close(att(feats), offset_attention_reference(att, feats), rtol=1e-9, atol=1e-9)


def test_grouped_offset_attention_query_and_key_maps_are_group_wise():
    att = GroupedOffsetAttention(64, groups=8)
    assert att.q_conv.weight.numel() == att.k_conv.weight.numel() == 64 * 64 // 8
    assert att.v_conv.weight.numel() == 64 * 64
    x = torch.randn(1, 64, 10)
    y = x.clone()
    y[:, :8] += 1.0  # only group 0's input channels change
    with torch.no_grad():
        changed = (att.q_conv(x) - att.q_conv(y)).abs().amax(dim=(0, 2)) > 0
    assert changed[:8].all() and not changed[8:].any()


def test_grouped_offset_attention_is_finite_on_equal_features_and_checks_its_input():
    att = GroupedOffsetAttention(16, groups=8).eval()
    with torch.no_grad():
        out = att(torch.zeros(1, 16, 2048))
    assert torch.isfinite(out).all()
    with pytest.raises(ConfigError, match="multiple of groups"):
        GroupedOffsetAttention(20, groups=8)
    with pytest.raises(ConfigError, match=r"\(B, 16, N\)"):
        att(torch.zeros(1, 8, 10))


# --- pair conv and PointOE ------------------------------------------------------------------------------------------

def test_pair_conv_is_a_kernel_1x2_stride_1x2_conv_with_bn_and_relu():
    torch.manual_seed(1)
    pc = PairConv(5, 7).double().eval()
    randomise_batch_norms(pc)
    x = torch.randn(2, 6, 8, 5, dtype=torch.float64)  # (B, M, K, C)
    weight = pc.linear.weight.reshape(7, 2, 5).permute(0, 2, 1).unsqueeze(2)  # (out, in, 1, 2)
    conv = torch.nn.functional.conv2d(x.permute(0, 3, 1, 2), weight, stride=(1, 2))  # (B, out, M, K/2)
    want = torch.relu(bn_eval(conv.permute(0, 2, 3, 1), pc.bn))
    with torch.no_grad():
        torch.testing.assert_close(pc(x), want, rtol=1e-10, atol=1e-10)
        assert pc(x).shape == (2, 6, 4, 7)


def octants_brute_force(points: np.ndarray, m: int, radius: float, mode: str) -> np.ndarray:
    """(m, 8) per query point i < m, the nearest/farthest other point within radius in each octant, indexed
    4*(dz>0) + 2*(dy>0) + (dx>0) (the paper's x-first order); the point itself where an octant is empty."""
    out = np.repeat(np.arange(m)[:, None], 8, axis=1)
    for i in range(m):
        best = [None] * 8
        for j in range(len(points)):
            d = points[j] - points[i]
            d2 = float(d @ d)
            if j == i or d2 > radius * radius:
                continue
            o = 4 * int(d[2] > 0) + 2 * int(d[1] > 0) + int(d[0] > 0)
            better = best[o] is None or (d2 < best[o][0] if mode == "nearest" else d2 > best[o][0])
            if better:
                best[o] = (d2, j)
        for o in range(8):
            if best[o] is not None:
                out[i, o] = best[o][1]
    return out


def pair_conv_reference(x: np.ndarray, pc: PairConv) -> np.ndarray:
    """(K, C) -> (K/2, C_out) for one point: out[k] = ReLU(BN(W [x[2k]; x[2k+1]]))."""
    w = pc.linear.weight.detach().numpy()
    bn = pc.bn
    scale = (bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().numpy()
    shift = (bn.bias - bn.running_mean * bn.weight / torch.sqrt(bn.running_var + bn.eps)).detach().numpy()
    return np.stack([np.maximum(w @ np.concatenate([x[2 * k], x[2 * k + 1]]) * scale + shift, 0)
                     for k in range(len(x) // 2)])


def test_point_oe_equals_a_per_point_loop():
    torch.manual_seed(2)
    rng = np.random.default_rng(2)
    pts = rng.uniform(-1, 1, (60, 3)) * [1.0, 1.0, 0.3]
    feats = rng.normal(size=(60, 4))
    oe = PointOE(4, 6, 5, radius=0.6).double().eval()
    randomise_batch_norms(oe)
    with torch.no_grad():
        got = oe(torch.from_numpy(pts)[None], torch.from_numpy(feats)[None], 20)[0].numpy()
    want = []
    for i in range(20):
        merged = []
        for mode, branch in (("nearest", oe.nearest), ("farthest", oe.farthest)):
            nbr = octants_brute_force(pts, 20, 0.6, mode)[i]
            x = np.concatenate([pts[nbr] - pts[i], feats[nbr]], axis=1)  # (8, 3 + C)
            for pc in branch:
                x = pair_conv_reference(x, pc)  # 8 -> 4 -> 2 -> 1
            merged.append(x[0])
        want.append(pair_conv_reference(np.stack(merged), oe.merge)[0])
    np.testing.assert_allclose(got, np.stack(want), rtol=1e-9, atol=1e-9)
    assert (octants_brute_force(pts, 20, 0.6, "nearest") != np.arange(20)[:, None]).any()
    assert (octants_brute_force(pts, 20, 0.6, "nearest") == np.arange(20)[:, None]).any()  # empty octants occur


def test_point_oe_branches_share_weights_only_when_asked():
    assert PointOE(0, 8, 8, 0.1).farthest is not PointOE(0, 8, 8, 0.1).nearest
    shared = PointOE(0, 8, 8, 0.1, share_branches=True)
    assert shared.farthest is shared.nearest
    with pytest.raises(ConfigError, match="4 input feature channels"):
        PointOE(4, 8, 8, 0.1)(torch.zeros(1, 10, 3), None, 5)


# --- the network and the model --------------------------------------------------------------------------------------

def test_stages_take_prefixes_of_the_fps_order_and_give_the_configured_widths():
    torch.manual_seed(3)
    net = MPOENetwork(SMALL).eval()
    points = torch.rand(2, 256, 3) * 2 - 1
    with torch.no_grad():
        xyz, feats = net.encode(points)
        out = net(points)
    for x, f, m, c in zip(xyz, feats, SMALL.stage_points, SMALL.widths, strict=True):
        assert x.shape == (2, m, 3) and f.shape == (2, c, m)
        assert torch.equal(x, points[:, :m])
    assert out.shape == (2, 32)
    torch.testing.assert_close(out.norm(dim=1), torch.ones(2))


def test_sampled_search_takes_octant_neighbours_from_the_stage_sample_only():
    torch.manual_seed(4)
    net = MPOENetwork(replace(SMALL, search_ref="sampled")).eval()
    points = torch.rand(1, 256, 3) * 2 - 1
    moved = points.clone()
    moved[:, 128:] += 0.05  # points FPS left out of stage 1 (first 128): never anyone's neighbour now
    with torch.no_grad():
        torch.testing.assert_close(net.encode(points)[1][0], net.encode(moved)[1][0])
        previous = MPOENetwork(replace(SMALL, search_ref="previous")).eval()
        assert not torch.allclose(previous.encode(points)[1][0], previous.encode(moved)[1][0])


def test_all_points_equal_give_a_finite_descriptor():
    net = MPOENetwork(SMALL).eval()
    with torch.no_grad():
        out = net(torch.zeros(1, 256, 3))
    assert torch.isfinite(out).all()


def test_the_network_takes_the_fps_order_first(real_data):
    from lpr_core.io.readers import read_kitti_bin

    config = load_detector_config(model="mpoe_net", overrides={"checkpoint": "none", "distance_threshold": 1.0})
    model = load_model(config, warn=lambda text: None)
    scan = read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")
    prepared = model.prepare(scan)
    points = model.to_tensors(model.views_of([prepared]))["points"][0].numpy()
    m = model.params.stage_points[0]
    np.testing.assert_array_equal(points[:m], prepared.points[fps_order(prepared.points, m)])
    assert sorted(map(tuple, points)) == sorted(map(tuple, prepared.points))  # a permutation: nothing lost
    out = model.describe([prepared])
    assert out.shape == (1, model.descriptor_dim) and np.isfinite(out).all()
    assert abs(float(np.linalg.norm(out)) - 1.0) < 1e-5


@pytest.mark.parametrize("eps", [1e-5, 1e-12])
def test_head_batchnorm_standardises_the_fc_outputs_of_real_scans_only_with_a_small_eps(real_data, eps):
    """Untrained, the FC outputs of eight real scans vary far less than torch's default eps (1e-5): the BatchNorm
    after the FC, on batch statistics as `training_batchnorm: [bn]` trains it, then leaves them tiny; with
    head_bn_eps 1e-12 it gives them unit variance."""
    from lpr_core.io.readers import read_kitti_bin

    config = load_detector_config(model="mpoe_net", overrides={"checkpoint": "none", "distance_threshold": 1.0,
                                                               "mpoe_net.head_bn_eps": eps})
    model = load_model(config, warn=lambda text: None)
    assert model.network.bn.eps == eps
    scans = sorted((real_data / "kitti_odometry/sequences").glob("*/velodyne/*.bin"))[:8]
    prepared = [model.prepare(read_kitti_bin(f)) for f in scans]
    net = model.network.eval()
    net.bn.train()  # the backbone's BatchNorms frozen, the head's on batch statistics
    out = []
    hook = net.bn.register_forward_hook(lambda module, inputs, output: out.append(output.detach()))
    with torch.no_grad():
        model.embed(model.to_tensors(model.views_of(prepared)))
    hook.remove()
    net.eval()
    spread = float(out[0].var(dim=0, unbiased=False).median())
    assert (spread < 1e-3) if eps == 1e-5 else (spread > 0.9)  # var / (var + eps): 4e-6 and 0.98 here
    with pytest.raises(ConfigError, match="head_bn_eps"):
        replace(SMALL, head_bn_eps=0.0)


def test_params_refuse_inconsistent_stages():
    with pytest.raises(ConfigError, match="radii needs one value per stage"):
        replace(SMALL, radii=(0.1, 0.2))
    with pytest.raises(ConfigError, match="non-increasing"):
        replace(SMALL, stage_points=(512, 64, 32, 16))
    with pytest.raises(ConfigError, match="multiples of attention_groups"):
        replace(SMALL, widths=(12, 16, 32, 32))
    with pytest.raises(ConfigError, match="search_ref"):
        replace(SMALL, search_ref="all")
    with pytest.raises(ConfigError, match="fp_widths needs one value per stage"):
        replace(SMALL, fp_widths=(8, 8, 8))


@pytest.mark.parametrize("name", ["mpoe_net.yaml", "mpoe_net_paper.yaml"])
def test_params_files_list_every_parameter(name):
    params = read_params_file(config_dir() / name)
    block = {k.split(".", 1)[1]: v for k, v in params.items() if k.startswith("mpoe_net.")}
    assert set(block) == {f.name for f in fields(MPOENetParams)}
    MPOENetParams.from_dict("mpoe_net", block)  # every value has its field's type


def test_the_default_is_the_params_default_and_the_paper_file_is_the_paper_size():
    default = read_params_file(config_dir() / "mpoe_net.yaml")
    params = MPOENetParams.from_dict("mpoe_net", {k.split(".", 1)[1]: v for k, v in default.items()
                                                  if k.startswith("mpoe_net.")})
    assert params == MPOENetParams()
    paper = read_params_file(config_dir() / "mpoe_net_paper.yaml")
    p = MPOENetParams.from_dict("mpoe_net", {k.split(".", 1)[1]: v for k, v in paper.items() if k.startswith("mpoe_net.")})
    assert p.stage_points == (2048, 1024, 512, 256) and p.radii == (0.1, 0.1, 0.25, 0.5)
    assert p.widths == (64, 128, 256, 512) and p.attention_groups == 8 and p.descriptor_dim == 256
    assert all(p.attention) and p.input_points == 4096
    count = sum(t.numel() for t in MPOENetwork(p).parameters())
    assert count * 4 > 10 * 1024 * 1024, f"the paper size ({count:,} parameters) is the one that needs its own file"
    assert asdict(params).keys() == asdict(p).keys()


def test_model_registers_and_takes_normalised_points():
    assert MPOENet.name == "mpoe_net" and MPOENet.normalized_input
    pre = load_detector_config(model="mpoe_net", overrides={"checkpoint": "none", "distance_threshold": 1.0}).preprocessing
    assert pre.num_points == MPOENetParams().input_points and pre.normalize
    model = MPOENet(MPOENetParams(), pre)
    prepared = PreparedScan(np.zeros((4096, 3), np.float32), None, 0)
    model.use_untrained_weights()
    assert np.isfinite(model.describe([prepared])).all()
