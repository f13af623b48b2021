"""GCP-Net's blocks (lpr_core.nn.graph_conv) against direct loops over points, supports and neighbours, and the
pooling order that keeps GCP-Net's descriptor independent of the order of the points."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lpr_core.errors import ConfigError
from lpr_core.nn.graph_conv import (
    GraphConv,
    GraphMaxPool,
    SurfaceConv,
    graph_neighbors,
    hash_order,
    neighbor_directions,
)


def cloud(n: int, seed: int, batch: int = 2) -> torch.Tensor:
    return torch.from_numpy(np.random.default_rng(seed).uniform(-1, 1, (batch, n, 3))).double()


def loop_neighbors(xyz: np.ndarray, k: int) -> list[list[int]]:
    """The k nearest other points of each point, nearest first (lower index first on ties)."""
    out = []
    for i in range(len(xyz)):
        d = [(float(np.sum((xyz[j] - xyz[i]) ** 2)), j) for j in range(len(xyz)) if j != i]
        out.append([j for _, j in sorted(d)[:k]])
    return out


def loop_theta(xyz: np.ndarray, i: int, n: int, direction: np.ndarray) -> float:
    """ReLU(cos) between the direction i -> n (zero when they coincide) and a support direction."""
    v = xyz[n] - xyz[i]
    norm = np.linalg.norm(v)
    unit = v / norm if norm > 0 else v
    return max(0.0, float(unit @ direction / np.linalg.norm(direction)))


def test_graph_neighbors_are_the_k_nearest_other_points_nearest_first():
    xyz = cloud(60, 0)
    idx = graph_neighbors(xyz, 7)
    assert idx.shape == (2, 60, 7)
    for b in range(2):
        assert idx[b].tolist() == loop_neighbors(xyz[b].numpy(), 7)


def test_surface_conv_equals_the_loop_over_points_supports_and_neighbours():
    torch.manual_seed(0)
    xyz = cloud(40, 1)
    idx = graph_neighbors(xyz, 6)
    conv = SurfaceConv(kernels=5, supports=3).double()
    with torch.inference_mode():
        out = conv(neighbor_directions(xyz, idx))
    assert out.shape == (2, 5, 40)
    dirs = conv.directions.detach().numpy().reshape(3, 3, 5)  # (xyz, support, kernel): the reference layout
    for b in range(2):
        pts, nbrs = xyz[b].numpy(), idx[b].numpy()
        for i in range(40):
            for k in range(5):
                want = sum(max(loop_theta(pts, i, n, dirs[:, s, k]) for n in nbrs[i]) for s in range(3))
                assert out[b, k, i].item() == pytest.approx(want, abs=1e-10)


def loop_graph_conv(conv: GraphConv, xyz: np.ndarray, feats: np.ndarray, nbrs: np.ndarray) -> np.ndarray:
    """out_i = W_c f_i + b_c + sum_s max_n theta(n, s) (W_s f_n + b_s), point by point (feats (N, C_in))."""
    Co, S = conv.out_channels, conv.supports
    W, bias = conv.weight.detach().numpy(), conv.bias.detach().numpy()
    dirs = conv.directions.detach().numpy().reshape(3, S, Co)
    out = np.zeros((len(xyz), Co))
    for i in range(len(xyz)):
        for o in range(Co):
            value = feats[i] @ W[:, o] + bias[o]
            for s in range(S):
                col = Co + s * Co + o
                value += max(loop_theta(xyz, i, n, dirs[:, s, o]) * (feats[n] @ W[:, col] + bias[col]) for n in nbrs[i])
            out[i, o] = value
    return out


@pytest.mark.parametrize("supports", [1, 3])
def test_graph_conv_equals_the_loop_in_inference_and_under_autograd(supports):
    torch.manual_seed(1)
    xyz = cloud(36, 2)
    idx = graph_neighbors(xyz, 5)
    dirs = neighbor_directions(xyz, idx)
    conv = GraphConv(4, 6, supports).double()
    feats = torch.randn(2, 4, 36, dtype=torch.float64)
    with torch.inference_mode():  # the chunked CPU path
        fast = conv(feats, idx, dirs)
    tracked = conv(feats.clone().requires_grad_(True), idx, dirs)  # the whole-tensor path autograd uses
    assert fast.shape == (2, 6, 36)
    torch.testing.assert_close(fast, tracked.detach(), rtol=0, atol=1e-12)
    for b in range(2):
        want = loop_graph_conv(conv, xyz[b].numpy(), feats[b].T.numpy(), idx[b].numpy())
        np.testing.assert_allclose(fast[b].T.numpy(), want, atol=1e-10)
    tracked.square().sum().backward()
    assert all(p.grad is not None and p.grad.abs().sum() > 0 for p in conv.parameters())


def test_graph_conv_chunks_cover_every_point(monkeypatch):
    """Chunks much smaller than the cloud (several per batch element, one straddling two) change nothing."""
    import lpr_core.nn.graph_conv as gc

    torch.manual_seed(2)
    xyz = cloud(50, 3)
    idx = graph_neighbors(xyz, 4)
    dirs = neighbor_directions(xyz, idx)
    conv = GraphConv(3, 8).double()
    feats = torch.randn(2, 3, 50, dtype=torch.float64)
    with torch.inference_mode():
        whole = conv(feats, idx, dirs)
        monkeypatch.setattr(gc, "CHUNK_ELEMENTS", 7 * 4 * 8)
        chunked = conv(feats, idx, dirs)
    torch.testing.assert_close(chunked, whole, rtol=0, atol=0)


def test_coincident_points_give_zero_directions_and_finite_features():
    xyz = torch.zeros(1, 30, 3)
    idx = graph_neighbors(xyz, 20)
    dirs = neighbor_directions(xyz, idx)
    assert torch.equal(dirs, torch.zeros_like(dirs))
    with torch.inference_mode():
        f = torch.relu(SurfaceConv(8)(dirs))
        out = GraphConv(8, 16)(f, idx, dirs)
    assert torch.isfinite(out).all()


def test_graph_max_pool_in_eval_keeps_the_prefix_with_the_max_over_its_nearest_other_points():
    xyz = cloud(64, 4)
    idx = graph_neighbors(xyz, 20)
    feats = torch.randn(2, 5, 64, dtype=torch.float64)
    pool = GraphMaxPool(rate=4, neighbors=4).eval()
    kept_xyz, pooled, keep = pool(xyz, feats, idx)
    assert kept_xyz.shape == (2, 16, 3) and pooled.shape == (2, 5, 16)
    assert torch.equal(keep, torch.arange(16).expand(2, 16)) and torch.equal(kept_xyz, xyz[:, :16])
    for b in range(2):
        nbrs = loop_neighbors(xyz[b].numpy(), 4)
        for m in range(16):
            want = np.max(feats[b].numpy()[:, nbrs[m]], axis=1)
            np.testing.assert_array_equal(pooled[b, :, m].numpy(), want)


def test_graph_max_pool_in_training_keeps_a_random_subset_of_distinct_points():
    xyz = cloud(64, 5)
    idx = graph_neighbors(xyz, 20)
    feats = torch.randn(2, 5, 64, dtype=torch.float64)
    pool = GraphMaxPool(rate=4, neighbors=4).train()
    torch.manual_seed(3)
    kept_xyz, pooled, keep = pool(xyz, feats, idx)
    _, _, again = pool(xyz, feats, idx)
    assert not torch.equal(keep, again)  # a new subset each pass
    for b in range(2):
        assert len(set(keep[b].tolist())) == 16
        nbrs = loop_neighbors(xyz[b].numpy(), 4)
        for m, i in enumerate(keep[b].tolist()):
            assert torch.equal(kept_xyz[b, m], xyz[b, i])
            np.testing.assert_array_equal(pooled[b, :, m].numpy(), np.max(feats[b].numpy()[:, nbrs[i]], axis=1))
    fixed = GraphMaxPool(rate=4, neighbors=4, random_in_training=False).train()
    assert torch.equal(fixed(xyz, feats, idx)[2], torch.arange(16).expand(2, 16))


def test_graph_max_pool_refuses_too_few_neighbours():
    xyz = cloud(16, 6)
    with pytest.raises(ConfigError, match="4 neighbours"):
        GraphMaxPool(neighbors=4)(xyz, torch.zeros(2, 3, 16), graph_neighbors(xyz, 3))


def test_hash_order_depends_on_the_point_set_not_on_its_order_and_prefixes_are_fair_samples():
    rng = np.random.default_rng(7)
    points = rng.uniform(-1, 1, (4096, 3)).astype(np.float32)
    points[100:140] = points[5]  # coincident points (padding by repetition) are interchangeable
    points = points[np.argsort(points[:, 0])]  # input order strongly correlated with x
    order = hash_order(points)
    assert sorted(order.tolist()) == list(range(4096))
    shuffled = points[rng.permutation(4096)]
    np.testing.assert_array_equal(shuffled[hash_order(shuffled)], points[order])
    prefix = points[order[:1024]]
    # a uniform random quarter: its x histogram follows the cloud's (sorted input order would fail this badly)
    counts, _ = np.histogram(prefix[:, 0], bins=8, range=(-1, 1))
    assert counts.min() > 0.6 * 1024 / 8 and counts.max() < 1.4 * 1024 / 8
    assert not np.array_equal(order[:1024], np.arange(1024))


def test_hash_order_refuses_empty_points():
    with pytest.raises(ConfigError, match="N >= 1"):
        hash_order(np.zeros((0, 3), np.float32))


@pytest.mark.parametrize("train_pooling", ["random", "prefix"])
def test_gcp_net_descriptor_ignores_point_order_and_pooling_is_random_only_in_training(train_pooling):
    """Eval mode pools the prefixes of to_tensors' order; training pools random subsets (the paper), or with
    train_pooling: prefix the same prefixes, so that two training passes over one batch agree."""
    from lpr_core.models.gcp_net import GCPNet, GCPNetParams
    from lpr_core.preprocess import PreparedScan, PreprocessConfig

    params = GCPNetParams(input_points=512, surface_channels=8, conv1_channels=8, conv2_channels=8, conv3_channels=8,
                          conv4_channels=16, clusters=4, descriptor_dim=16, train_pooling=train_pooling)
    pre = PreprocessConfig(sampling="random", num_points=512, normalize=True)
    model = GCPNet(params, pre)
    model.use_untrained_weights()
    points = np.random.default_rng(8).uniform(-1, 1, (512, 3)).astype(np.float32)
    scan = PreparedScan(points=points, intensity=None, stamp_ns=0)
    shuffled = PreparedScan(points=points[np.random.default_rng(9).permutation(512)], intensity=None, stamp_ns=0)
    a, b = model.describe([scan]), model.describe([shuffled])
    np.testing.assert_array_equal(a, b)
    assert np.linalg.norm(a) == pytest.approx(1.0, abs=1e-5)
    net = model.network.train()
    inputs = model.to_tensors(model.views_of([scan, shuffled]))
    torch.manual_seed(0)
    first = model.embed(inputs)
    second = model.embed(inputs)
    if train_pooling == "random":
        assert not torch.allclose(first, second)  # training draws new pooling subsets
    else:
        torch.testing.assert_close(first, second, rtol=0, atol=1e-6)
    net.eval()


def test_gcp_net_refuses_an_unknown_pooling_mode():
    from lpr_core.models.gcp_net import GCPNetParams

    with pytest.raises(ConfigError, match="train_pooling must be random or prefix"):
        GCPNetParams(train_pooling="fps")
    with pytest.raises(ConfigError, match="pool_order must be fps or hash"):
        GCPNetParams(pool_order="random")


@pytest.mark.parametrize("order", ["fps", "hash"])
def test_gcp_net_descriptor_under_a_float_level_change_of_the_points_stays_with_fps_and_moves_with_hash(order):
    """Points one float step away (as a scan turned by 180 degrees twice is): the FPS order keeps the same points
    for the eval-mode pooling, the coordinate hash draws another subset (and, on the shipped checkpoint, moves
    the descriptor by about its calibrated threshold: doc/training_history.md, GCP-Net)."""
    from lpr_core.models.gcp_net import GCPNet, GCPNetParams
    from lpr_core.preprocess import PreparedScan, PreprocessConfig

    params = GCPNetParams(input_points=512, surface_channels=8, conv1_channels=8, conv2_channels=8, conv3_channels=8,
                          conv4_channels=16, clusters=4, descriptor_dim=16, pool_order=order)
    model = GCPNet(params, PreprocessConfig(sampling="random", num_points=512, normalize=True))
    model.use_untrained_weights()
    points = np.random.default_rng(8).uniform(-1, 1, (512, 3)).astype(np.float32)
    scan = PreparedScan(points=points, intensity=None, stamp_ns=0)
    back = PreparedScan(points=np.nextafter(points, np.float32(2)), intensity=None, stamp_ns=0)
    assert 0 < np.abs(back.points - points).max() < 1e-6
    a, b = model.describe([scan]), model.describe([back])
    if order == "fps":
        assert np.linalg.norm(a - b) < 1e-4
    else:
        assert np.linalg.norm(a - b) > 1e-3
