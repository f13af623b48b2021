"""lpr_core.nn shared blocks against plain references (Python loops, scipy, formulas written out) on small inputs."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from lpr_core.errors import ConfigError
from lpr_core.nn import neighbors
from lpr_core.nn.dct import dct_ii, dct_matrix
from lpr_core.nn.mlp import SharedMLP
from lpr_core.nn.neighbors import ball_query, gather_features, index_points, knn, knn_search, octant_search
from lpr_core.nn.pooling import ContextGating, GeM, NetVLAD
from lpr_core.nn.propagation import FeaturePropagation, three_nn_interpolate
from lpr_core.nn.sampling import (
    farthest_from_centroid,
    farthest_point_sample,
    fps_order,
    fps_permutation,
    fps_reorder,
    random_sample,
)

RNG_SEED = 7


def cloud(n: int, seed: int = RNG_SEED, dtype: np.dtype = np.float64) -> np.ndarray:
    """A flat street-like cloud: wide in x, y, thin in z."""
    return (np.random.default_rng(seed).normal(size=(n, 3)) * [20.0, 20.0, 2.0]).astype(dtype)


def fps_loop(points: np.ndarray, m: int, start: int) -> np.ndarray:
    """Textbook FPS: each pick the point whose distance to the picks so far is largest (first such index)."""
    dist = np.full(len(points), np.inf)
    picks = [start]
    for _ in range(m - 1):
        dist = np.minimum(dist, ((points - points[picks[-1]]) ** 2).sum(axis=1))
        picks.append(int(np.argmax(dist)))
    return np.array(picks)


def knn_loop(q: np.ndarray, r: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
    """Per query point: all reference points sorted by (squared distance, index), the first k."""
    d2s, idxs = [], []
    for p in q:
        d2 = [float(((p - x) ** 2).sum()) for x in r]
        order = sorted(range(len(r)), key=lambda j: (d2[j], j))[:k]
        idxs.append(order)
        d2s.append([d2[j] for j in order])
    return np.array(d2s), np.array(idxs)


def octant_loop(q: np.ndarray, r: np.ndarray, radius: float, mode: str, own: np.ndarray) -> np.ndarray:
    """PointSIFT cube_select written out: skip the point itself, keep the first strictly nearer/farther per octant."""
    out = np.repeat(own[:, None], 8, axis=1)
    for i, p in enumerate(q):
        best = [None] * 8
        for j, x in enumerate(r):
            if j == own[i]:
                continue
            d = x - p
            d2 = float((d * d).sum())
            if d2 > radius * radius:
                continue
            o = 4 * int(d[0] > 0) + 2 * int(d[1] > 0) + int(d[2] > 0)
            if best[o] is None or (d2 < best[o] if mode == "nearest" else d2 > best[o]):
                best[o] = d2
                out[i, o] = j
    return out


@pytest.fixture(params=["brute", "kdtree"])
def search_path(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Run a neighbour test once through torch brute force and once through cKDTree."""
    monkeypatch.setattr(neighbors, "BRUTE_FORCE_PAIRS", 1 << 40 if request.param == "brute" else 0)
    monkeypatch.setattr(neighbors, "OCTANT_QUERY_CHUNK", 16)  # several chunks of queries on the cKDTree path
    monkeypatch.setattr(neighbors, "CHUNK_ELEMENTS", 1000)  # several chunks of queries on the brute-force path
    return request.param


# ---------------------------------------------------------------------------------------------------- sampling


def test_fps_order_equals_textbook_fps_from_the_point_farthest_from_the_centroid():
    points = cloud(600)
    got = fps_order(points, 150)
    assert got.dtype == np.int64 and got.shape == (150,)
    assert got[0] == farthest_from_centroid(points)
    np.testing.assert_array_equal(got, fps_loop(points, 150, int(got[0])))


@pytest.mark.parametrize("quantised", [False, True])
def test_fps_order_picks_the_same_points_in_the_same_order_whatever_the_input_order(quantised):
    points = cloud(2000, seed=3)
    if quantised:  # float16-stored keyframes: many exactly equal distances
        points = np.round(points * 4) / 4
    base = points[fps_order(points, 300)]
    for seed in range(3):
        perm = np.random.default_rng(seed).permutation(len(points))
        np.testing.assert_array_equal(points[perm][fps_order(points[perm], 300)], base)


def test_fps_order_on_a_real_scan_is_input_order_independent(real_data):
    scan = np.fromfile(real_data / "kitti_object" / "velodyne" / "000000.bin", dtype=np.float32).reshape(-1, 4)[::12, :3]
    base = scan[fps_order(scan, 1024)]
    perm = np.random.default_rng(0).permutation(len(scan))
    np.testing.assert_array_equal(scan[perm][fps_order(scan[perm], 1024)], base)
    nearest_gap = np.sort(np.linalg.norm(base[:, None] - base[None], axis=-1), axis=1)[:, 1]
    assert nearest_gap.min() > 0.0  # distinct points


def test_fps_order_with_more_samples_than_points_lists_all_then_repeats():
    points = cloud(5)
    got = fps_order(points, 12)
    np.testing.assert_array_equal(got[:5], fps_loop(points, 5, farthest_from_centroid(points)))
    np.testing.assert_array_equal(got[5:10], got[:5])
    np.testing.assert_array_equal(got[10:], got[:2])


def test_fps_order_degenerate_clouds():
    assert fps_order(np.zeros((1, 3)), 4).tolist() == [0, 0, 0, 0]
    same = fps_order(np.ones((50, 3)), 20)  # all points equal: still 20 distinct indices
    assert len(set(same.tolist())) == 20
    two_places = np.repeat(np.array([[0.0, 0, 0], [5.0, 0, 0]]), 10, axis=0)
    got = fps_order(two_places, 6)
    assert len(set(got.tolist())) == 6 and {tuple(p) for p in two_places[got[:2]]} == {(0, 0, 0), (5, 0, 0)}


def test_fps_order_refuses_bad_input():
    with pytest.raises(ConfigError, match="NaN"):
        fps_order(np.array([[0.0, 0, 0], [np.nan, 0, 0]]), 1)
    with pytest.raises(ConfigError, match="shape"):
        fps_order(np.zeros((0, 3)), 1)
    with pytest.raises(ConfigError, match="m must be"):
        fps_order(np.zeros((4, 3)), 0)


def test_fps_reorder_puts_the_fps_sample_first_and_keeps_the_rest_in_order():
    points = np.column_stack([cloud(300), np.arange(300.0)])  # an extra column travels with its point
    got = fps_reorder(points, 40)
    order = fps_order(points[:, :3], 40)
    np.testing.assert_array_equal(got[:40], points[order])
    rest = np.setdiff1d(np.arange(300), order)
    np.testing.assert_array_equal(got[40:, 3], rest.astype(float))
    assert sorted(fps_permutation(points, 40).tolist()) == list(range(300))


def test_batched_torch_fps_equals_textbook_fps_per_cloud():
    clouds = np.stack([cloud(400, seed=1), cloud(400, seed=2)])
    got = farthest_point_sample(torch.from_numpy(clouds), 64)
    assert got.shape == (2, 64) and got.dtype == torch.long
    for b in range(2):
        start = farthest_from_centroid(clouds[b])
        np.testing.assert_array_equal(got[b].numpy(), fps_loop(clouds[b], 64, start))
    np.testing.assert_array_equal(got[0].numpy(), fps_order(clouds[0], 64))


def test_batched_torch_fps_degenerate_clouds():
    same = farthest_point_sample(torch.ones(1, 30, 3), 10)
    assert len(set(same[0].tolist())) == 10
    few = farthest_point_sample(torch.from_numpy(cloud(3))[None], 7)
    assert few[0, 3:6].tolist() == few[0, :3].tolist() and sorted(few[0, :3].tolist()) == [0, 1, 2]
    assert farthest_point_sample(torch.zeros(2, 1, 3), 2).tolist() == [[0, 0], [0, 0]]
    with pytest.raises(ConfigError, match="xyz"):
        farthest_point_sample(torch.zeros(4, 3), 2)


def test_random_sample_is_distinct_up_to_n_then_repeats_and_follows_the_generator():
    a = random_sample(100, 30, torch.Generator().manual_seed(1))
    assert len(set(a.tolist())) == 30 and int(a.max()) < 100
    assert a.tolist() == random_sample(100, 30, torch.Generator().manual_seed(1)).tolist()
    b = random_sample(5, 12)
    assert set(b[:5].tolist()) == set(range(5)) and b.shape == (12,)


# ---------------------------------------------------------------------------------------------------- neighbours


def test_knn_equals_sorted_distances(search_path):
    q, r = cloud(70, seed=1), cloud(300, seed=2)
    d2, idx = knn_search(torch.from_numpy(q)[None], torch.from_numpy(r)[None], 9)
    ref_d2, ref_idx = knn_loop(q, r, 9)
    np.testing.assert_array_equal(idx[0].numpy(), ref_idx)
    np.testing.assert_allclose(d2[0].numpy(), ref_d2, rtol=1e-12)


def test_knn_on_a_grid_with_ties_is_nearest_first_then_lower_index(search_path):
    grid = np.stack(np.meshgrid(np.arange(6.0), np.arange(6.0), np.arange(3.0), indexing="ij"), -1).reshape(-1, 3)
    x = torch.from_numpy(grid)[None]
    d2, idx = knn_search(x, x, 7)
    ref_d2, _ = knn_loop(grid, grid, 7)
    np.testing.assert_allclose(d2[0].numpy(), ref_d2, rtol=1e-15)  # same distances even where ties pick other points
    assert (idx[0, :, 0] == torch.arange(len(grid))).all()  # self first
    tied = d2[0, :, 1:] == d2[0, :, :-1]
    assert (idx[0, :, 1:][tied] > idx[0, :, :-1][tied]).all()
    # the chosen ties must be true distances of those points
    np.testing.assert_allclose(((grid[idx[0].numpy()] - grid[:, None]) ** 2).sum(-1), d2[0].numpy(), rtol=1e-15)


def test_knn_self_index_puts_each_point_first_among_duplicates(search_path):
    x = torch.zeros(2, 40, 3)
    own = torch.arange(40).expand(2, 40)
    idx = knn(x, x, 8, self_index=own)
    assert (idx[..., 0] == own).all()
    assert all(len(set(row.tolist())) == 8 for row in idx.reshape(-1, 8))


def test_knn_with_fewer_points_than_k_repeats_what_it_found(search_path):
    r = torch.from_numpy(cloud(5))[None]
    q = torch.from_numpy(cloud(400, seed=9))[None]
    idx = knn(q, r, 16)
    _, ref = knn_loop(q[0].numpy(), r[0].numpy(), 5)
    np.testing.assert_array_equal(idx[0].numpy(), ref[:, np.arange(16) % 5])
    one = knn(q, r[:, :1], 3)
    assert (one == 0).all() and one.shape == (1, 400, 3)


def test_neighbour_searches_on_a_cloud_of_equal_points(search_path):
    x = torch.full((1, 30, 3), 2.5)
    idx = knn(x, x, 4)
    assert idx.shape == (1, 30, 4)
    assert all(row.tolist() == sorted(set(row.tolist())) for row in idx[0])  # all tied: 4 distinct, lower index first
    assert (ball_query(x, x, 0.1, 4) == idx).all()
    octants = octant_search(x, x, 0.1)[0]
    assert octants[:, 0].tolist() == [1] + [0] * 29  # dx = dy = dz = 0: octant 0, the lowest other index
    assert (octants[:, 1:] == torch.arange(30)[:, None]).all()  # the rest are empty: the point itself
    half = knn(x.half(), x.half(), 4)
    assert (half == idx).all()


def test_knn_float32_kdtree_matches_brute_force(monkeypatch):
    q = torch.from_numpy(cloud(1000, seed=4, dtype=np.float32))[None]
    monkeypatch.setattr(neighbors, "BRUTE_FORCE_PAIRS", 0)
    fast = knn(q, q, 16)
    monkeypatch.setattr(neighbors, "BRUTE_FORCE_PAIRS", 1 << 40)
    assert (fast == knn(q, q, 16)).float().mean() > 0.999  # float32 vs float64 rounding may swap a near tie


def test_ball_query_takes_neighbours_inside_the_radius_and_pads_with_the_nearest(search_path):
    r = cloud(300, seed=5) / 10
    q = r[:60]
    got = ball_query(torch.from_numpy(q)[None], torch.from_numpy(r)[None], 0.6, 10)[0].numpy()
    d2, idx = knn_loop(q, r, 10)
    want = np.where(d2 <= 0.36, idx, idx[:, :1])
    np.testing.assert_array_equal(got, want)
    assert (got[:, 0] == np.arange(60)).all()
    assert (want == want[:, :1]).sum() > 60 and (want != want[:, :1]).sum() > 60  # both cases occur


@pytest.mark.parametrize("mode", ["nearest", "farthest"])
def test_octant_search_equals_the_pointsift_loop(search_path, mode):
    r = cloud(300, seed=6) / 20
    own = np.arange(80)
    got = octant_search(torch.from_numpy(r[:80])[None], torch.from_numpy(r)[None], 0.35, mode)[0].numpy()
    want = octant_loop(r[:80], r, 0.35, mode, own)
    np.testing.assert_array_equal(got, want)
    assert (want == own[:, None]).any() and (want != own[:, None]).any()  # empty and filled octants both occur


def test_octant_search_with_self_index_for_a_subset_and_a_radius_that_holds_nothing(search_path):
    r = cloud(300, seed=8) / 20
    own = np.random.default_rng(0).choice(300, 50, replace=False)
    q = torch.from_numpy(r[own])[None]
    got = octant_search(q, torch.from_numpy(r)[None], 0.3, "nearest", torch.from_numpy(own)[None])[0].numpy()
    np.testing.assert_array_equal(got, octant_loop(r[own], r, 0.3, "nearest", own))
    tiny = octant_search(q, torch.from_numpy(r)[None], 1e-9, "farthest", torch.from_numpy(own)[None])[0].numpy()
    np.testing.assert_array_equal(tiny, np.repeat(own[:, None], 8, axis=1))


def test_octant_search_puts_a_point_on_an_axis_in_the_lower_octant():
    ref = torch.tensor([[[0.0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, -1], [1, 1, 1]]], dtype=torch.float64)
    got = octant_search(ref[:, :1], ref, 2.0, "nearest")[0, 0].tolist()
    # dx=1,dy=0,dz=0 -> 4; dy=1 -> 2; dz=-1 -> 0; (1,1,1) -> 7; others empty -> itself (0)
    assert got == [3, 0, 2, 0, 1, 0, 0, 4]


def test_neighbour_searches_refuse_bad_input():
    x = torch.zeros(1, 4, 3)
    with pytest.raises(ConfigError, match="batch"):
        knn(x, torch.zeros(2, 4, 3), 2)
    with pytest.raises(ConfigError, match="k must be"):
        knn(x, x, 0)
    with pytest.raises(ConfigError, match="radius"):
        ball_query(x, x, 0.0, 2)
    with pytest.raises(ConfigError, match="mode"):
        octant_search(x, x, 1.0, "middle")
    with pytest.raises(ConfigError, match="self_index"):
        octant_search(torch.zeros(1, 5, 3), x, 1.0)


def test_index_points_and_gather_features_pick_the_indexed_rows():
    values = torch.randn(2, 10, 4)
    idx = torch.randint(0, 10, (2, 3, 5))
    got = index_points(values, idx)
    assert got.shape == (2, 3, 5, 4)
    feats = values.transpose(1, 2)
    gathered = gather_features(feats, idx)
    for b in range(2):
        for m in range(3):
            for j in range(5):
                assert torch.equal(got[b, m, j], values[b, idx[b, m, j]])
                assert torch.equal(gathered[b, :, m, j], feats[b, :, idx[b, m, j]])
    assert index_points(values, idx[:, 0, 0:1]).shape == (2, 1, 4)


# ---------------------------------------------------------------------------------------------------- DCT


@pytest.mark.parametrize(("shape", "dim"), [((7,), -1), ((3, 16, 5), 1), ((2, 4, 6, 32), -1), ((5, 2, 3), 0)])
def test_dct_ii_equals_scipy_orthonormal_dct(shape, dim):
    import scipy.fft

    x = np.random.default_rng(1).normal(size=shape)
    got = dct_ii(torch.from_numpy(x), dim=dim).numpy()
    np.testing.assert_allclose(got, scipy.fft.dct(x, type=2, norm="ortho", axis=dim), atol=1e-12)
    got32 = dct_ii(torch.from_numpy(x.astype(np.float32)), dim=dim)
    assert got32.dtype == torch.float32
    np.testing.assert_allclose(got32.numpy(), scipy.fft.dct(x, type=2, norm="ortho", axis=dim), atol=1e-5)


def test_dct_matrix_is_orthonormal_cached_and_differentiable_through():
    d = dct_matrix(16, dtype=torch.float64)
    torch.testing.assert_close(d @ d.T, torch.eye(16, dtype=torch.float64))
    assert dct_matrix(16, dtype=torch.float64) is d
    assert dct_matrix(1).tolist() == [[1.0]]
    x = torch.randn(3, 16, requires_grad=True)
    dct_ii(x).square().sum().backward()  # orthonormal: the gradient of |Dx|^2 is 2x
    torch.testing.assert_close(x.grad, 2 * x.detach(), atol=1e-5, rtol=1e-5)


# ---------------------------------------------------------------------------------------------------- pooling


def randomise_batch_norms(module: torch.nn.Module, seed: int = 0) -> None:
    """Non-trivial BN affine parameters and running statistics, so a reference that ignores BN cannot pass."""
    g = torch.Generator().manual_seed(seed)
    for bn in module.modules():
        if isinstance(bn, torch.nn.BatchNorm1d):
            with torch.no_grad():
                n = bn.num_features
                bn.weight.copy_(0.5 + torch.rand(n, generator=g, dtype=bn.weight.dtype))
                bn.bias.copy_(torch.randn(n, generator=g, dtype=bn.bias.dtype) * 0.3)
                bn.running_mean.copy_(torch.randn(n, generator=g, dtype=bn.running_mean.dtype) * 0.2)
                bn.running_var.copy_(0.5 + torch.rand(n, generator=g, dtype=bn.running_var.dtype))


def bn_reference(x: np.ndarray, bn: torch.nn.BatchNorm1d, training: bool) -> np.ndarray:
    """BatchNorm over the rows of x (R, F): batch statistics (biased variance) in training, running ones in eval."""
    if training:
        mean, var = x.mean(axis=0), x.var(axis=0)
    else:
        mean, var = bn.running_mean.numpy(), bn.running_var.numpy()
    return (x - mean) / np.sqrt(var + bn.eps) * bn.weight.detach().numpy() + bn.bias.detach().numpy()


def gating_reference(x: np.ndarray, gate: ContextGating, training: bool) -> np.ndarray:
    z = bn_reference(x @ gate.gating_weights.detach().numpy(), gate.bn1, training)
    return x / (1 + np.exp(-z))


def netvlad_reference(net: NetVLAD, x: np.ndarray, training: bool) -> tuple[np.ndarray, np.ndarray]:
    """NetVLADLoupe written out: sum_n a_nk (x_n - c_k) per cluster, intra-norm, flatten C-major, L2, FC, BN, gating."""
    B, C, N = x.shape
    K = net.clusters
    W = net.cluster_weights.detach().numpy()
    centres = net.cluster_weights2.detach().numpy()[0]  # (C, K)
    logits = bn_reference(np.einsum("bcn,ck->bnk", x, W).reshape(B * N, K), net.bn1, training).reshape(B, N, K)
    soft = np.exp(logits - logits.max(-1, keepdims=True))
    soft /= soft.sum(-1, keepdims=True)
    vlad = np.zeros((B, C, K))
    for b in range(B):
        for k in range(K):
            for n in range(N):
                vlad[b, :, k] += soft[b, n, k] * (x[b, :, n] - centres[:, k])
            vlad[b, :, k] /= max(np.linalg.norm(vlad[b, :, k]), 1e-12)
    flat = vlad.reshape(B, C * K)
    flat /= np.linalg.norm(flat, axis=1, keepdims=True)
    if net.fc_rank is None:
        fc = net.hidden1_weights.detach().numpy()
    else:
        fc = net.hidden1_weights_a.detach().numpy() @ net.hidden1_weights_b.detach().numpy()
    out = bn_reference(flat @ fc, net.bn2, training)
    if net.context_gating is not None:
        out = gating_reference(out, net.context_gating, training)
    return flat, out


def test_gem_equals_the_generalised_mean():
    x = torch.rand(2, 3, 10, dtype=torch.float64) * 2 - 0.5  # some negatives: clamped to eps
    gem = GeM(p=2.5).double()
    got = gem(x)
    xn = np.maximum(x.numpy(), 1e-6)
    want = np.array([[np.mean(xn[b, c] ** 2.5) ** (1 / 2.5) for c in range(3)] for b in range(2)])
    np.testing.assert_allclose(got.detach().numpy(), want, rtol=1e-12)
    got.sum().backward()
    assert gem.p.grad is not None and torch.isfinite(gem.p.grad).all()
    fixed = GeM(p=1.0, learn_p=False)
    assert not list(fixed.parameters())
    torch.testing.assert_close(fixed(torch.ones(1, 2, 1)), torch.ones(1, 2))  # N = 1


@pytest.mark.parametrize("training", [False, True])
def test_context_gating_equals_x_times_sigmoid_of_bn_of_xw(training):
    gate = ContextGating(6).double()
    randomise_batch_norms(gate)
    gate.train(training)
    x = torch.randn(5, 6, dtype=torch.float64)
    want = gating_reference(x.numpy(), gate, training)
    np.testing.assert_allclose(gate(x).detach().numpy(), want, rtol=1e-10, atol=1e-12)
    plain = ContextGating(6, batch_norm=False).double()
    z = x.numpy() @ plain.gating_weights.detach().numpy() + plain.gating_biases.detach().numpy()
    np.testing.assert_allclose(plain(x).detach().numpy(), x.numpy() / (1 + np.exp(-z)), rtol=1e-10)


@pytest.mark.parametrize("training", [False, True])
@pytest.mark.parametrize("fc_rank", [None, 3])
def test_netvlad_equals_netvladloupe_written_out(training, fc_rank):
    torch.manual_seed(0)
    net = NetVLAD(feature_dim=5, clusters=4, output_dim=6, gating=True, fc_rank=fc_rank).double()
    randomise_batch_norms(net)
    net.train(training)
    x = torch.randn(3, 5, 11, dtype=torch.float64)
    want_vlad, want = netvlad_reference(net, x.numpy(), training)
    np.testing.assert_allclose(net.vlad_vector(x).detach().numpy(), want_vlad, rtol=1e-10, atol=1e-12)
    np.testing.assert_allclose(net(x).detach().numpy(), want, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(net(x[..., None]).detach().numpy(), want, rtol=1e-9, atol=1e-12)  # (B, C, N, 1)


def test_netvlad_vector_is_unit_length_with_equal_cluster_blocks_and_finite_on_degenerate_input():
    net = NetVLAD(feature_dim=8, clusters=4, output_dim=16, gating=False).eval()
    inputs = (torch.randn(2, 8, 50), torch.zeros(2, 8, 50), torch.ones(2, 8, 1), torch.randn(1, 8, 3) * 1e6)
    assert (net.vlad_vector(inputs[0]).reshape(2, 8, 4).norm(dim=1) > 0.4).all()
    for x in inputs:
        vlad = net.vlad_vector(x)
        torch.testing.assert_close(vlad.norm(dim=1), torch.ones(len(x)))
        blocks = vlad.reshape(len(x), 8, 4).norm(dim=1)  # each cluster intra-normalised: 1/sqrt(K) after L2 ...
        used = blocks > 1e-6  # ... except clusters that got no assignment at all (a saturated softmax): 0
        torch.testing.assert_close(blocks, used / used.sum(1, keepdim=True).sqrt())
        assert torch.isfinite(net(x)).all() and net(x).shape == (len(x), 16)


def test_netvlad_low_rank_fc_is_smaller_and_trains():
    full = NetVLAD(64, 16, 32)
    low = NetVLAD(64, 16, 32, fc_rank=8)
    count = lambda m: sum(p.numel() for p in m.parameters())  # noqa: E731
    assert count(full) - count(low) == 64 * 16 * 32 - (64 * 16 * 8 + 8 * 32)
    out = low(torch.randn(4, 64, 20))
    out.square().sum().backward()
    assert low.hidden1_weights_a.grad.abs().sum() > 0 and low.hidden1_weights_b.grad.abs().sum() > 0
    with pytest.raises(ConfigError, match="64"):
        low(torch.randn(2, 32, 20))


# ---------------------------------------------------------------------------------------------------- MLP, propagation


def test_shared_mlp_is_conv_bn_act_per_point():
    mlp = SharedMLP([4, 8, 3]).double().eval()
    randomise_batch_norms(mlp)
    assert [type(m).__name__ for m in mlp] == ["Conv1d", "BatchNorm1d", "ReLU", "Conv1d", "BatchNorm1d", "ReLU"]
    x = torch.randn(2, 4, 9, dtype=torch.float64)
    h = x.numpy()
    for conv, bn in ((mlp[0], mlp[1]), (mlp[3], mlp[4])):
        assert conv.bias is None  # BN follows
        z = np.einsum("oc,bcn->bno", conv.weight.detach().numpy()[:, :, 0], h)
        h = np.maximum(bn_reference(z.reshape(-1, z.shape[-1]), bn, False).reshape(z.shape), 0).transpose(0, 2, 1)
    np.testing.assert_allclose(mlp(x).detach().numpy(), h, rtol=1e-10, atol=1e-12)


def test_shared_mlp_2d_and_a_plain_last_layer():
    mlp = SharedMLP([3, 5, 2], dim=2, act="leaky_relu", last_act=False)
    assert [type(m).__name__ for m in mlp] == ["Conv2d", "BatchNorm2d", "LeakyReLU", "Conv2d"]
    assert mlp[3].bias is not None
    out = mlp(torch.randn(2, 3, 7, 4))
    assert out.shape == (2, 2, 7, 4) and (out < 0).any()  # no activation after the last layer
    with pytest.raises(ConfigError, match="activation"):
        SharedMLP([3, 4], act="swish")
    with pytest.raises(ConfigError, match="at least"):
        SharedMLP([3])


def interpolate_loop(target: np.ndarray, source: np.ndarray, feats: np.ndarray, k: int, squared: bool) -> np.ndarray:
    d2, idx = knn_loop(target, source, k)
    out = np.zeros((feats.shape[0], len(target)))
    for m in range(len(target)):
        w = 1 / ((d2[m] if squared else np.sqrt(d2[m])) + 1e-8)
        w /= w.sum()
        for j in range(len(idx[m])):
            out[:, m] += w[j] * feats[:, idx[m, j]]
    return out


@pytest.mark.parametrize("squared", [False, True])
def test_three_nn_interpolate_equals_inverse_distance_weighting(squared):
    target, source = cloud(40, seed=1), cloud(25, seed=2)
    feats = np.random.default_rng(3).normal(size=(2, 6, 25))
    got = three_nn_interpolate(torch.from_numpy(np.stack([target, target])), torch.from_numpy(np.stack([source, source])),
                               torch.from_numpy(feats), squared_distance=squared)
    assert got.shape == (2, 6, 40)
    for b in range(2):
        np.testing.assert_allclose(got[b].numpy(), interpolate_loop(target, source, feats[b], 3, squared), rtol=1e-10)


def test_three_nn_interpolate_on_sources_few_sources_and_gradient():
    source = torch.from_numpy(cloud(10))[None]
    feats = torch.randn(1, 4, 10, dtype=torch.float64, requires_grad=True)
    on_sources = three_nn_interpolate(source, source, feats)
    torch.testing.assert_close(on_sources, feats.detach(), atol=1e-6, rtol=1e-6)
    on_sources.sum().backward()
    assert feats.grad is not None and feats.grad.abs().sum() > 0
    target = torch.from_numpy(cloud(7, seed=5))[None]
    two = three_nn_interpolate(target, source[:, :2], feats[:, :, :2].detach())
    want = interpolate_loop(target[0].numpy(), source[0, :2].numpy(), feats[0, :, :2].detach().numpy(), 2, False)
    np.testing.assert_allclose(two[0].numpy(), want, rtol=1e-10)
    one = three_nn_interpolate(target, source[:, :1], feats[:, :, :1].detach())
    torch.testing.assert_close(one, feats[:, :, :1].detach().expand(1, 4, 7))


def test_feature_propagation_interpolates_concats_the_skip_and_applies_the_mlp():
    torch.manual_seed(0)
    fp = FeaturePropagation(in_channels=6, skip_channels=3, mlp=[8, 5]).double().eval()
    target, source = torch.from_numpy(cloud(30, seed=1))[None], torch.from_numpy(cloud(12, seed=2))[None]
    src_f, skip = torch.randn(1, 6, 12, dtype=torch.float64), torch.randn(1, 3, 30, dtype=torch.float64)
    got = fp(target, source, skip, src_f)
    torch.testing.assert_close(got, fp.mlp(torch.cat([three_nn_interpolate(target, source, src_f), skip], dim=1)))
    assert got.shape == (1, 5, 30)
    no_skip = FeaturePropagation(6, 0, [4]).eval()
    assert no_skip(target.float(), source[:, :1].float(), None, src_f[:, :, :1].float()).shape == (1, 4, 30)
    with pytest.raises(ConfigError, match="target_feats"):
        fp(target, source, None, src_f)
    with pytest.raises(ConfigError, match="source channels"):
        fp(target, source, skip, src_f[:, :2])
