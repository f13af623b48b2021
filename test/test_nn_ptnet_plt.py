"""PTNet-PLT's blocks against plain references: KPConv vs a loop over points, neighbours and kernel points; the cube
partition vs a dictionary of cells; cube attention vs softmax(QK^T/sqrt(d))V written out per cube; token
cross-attention vs its formula; and the model: intensity scales of real scans from several drivers, the input
features, stage prefixes, point-order invariance of to_tensors, a real KITTI scan, parameter counts and configs."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch

from lpr_core.config import load_detector_config
from lpr_core.errors import ConfigError
from lpr_core.io.readers import read_kitti_bin, read_nclt_bin, read_pcd
from lpr_core.models import load_model
from lpr_core.models.ptnet_plt import (
    PTNetPLT,
    PTNetPLTParams,
    canonical_order,
    intensity_full_scale,
    normalize_intensity,
    point_features,
    stage_permutation,
    voxel_pick,
)
from lpr_core.nn.cube_attention import (
    CubeAttention,
    ShiftedCubeAttention,
    TokenCrossAttention,
    cube_partition,
)
from lpr_core.nn.kpconv import KPConv, kernel_points
from lpr_core.nn.neighbors import knn
from lpr_core.nn.sampling import fps_order
from lpr_core.preprocess import PreparedScan

REPO = Path(__file__).resolve().parents[1]


def small_model(**changes) -> PTNetPLT:
    """A PTNet-PLT on 600-point scans (stages 256/64/16/4), untrained: fast enough for block-level checks."""
    values = {"checkpoint": "none", "preprocessing.num_points": 600, "ptnet_plt.input_points": 600,
              "ptnet_plt.stage_points": [256, 64, 16, 4], **changes}
    return load_model(load_detector_config(model="ptnet_plt", overrides=values), warn=lambda text: None)


def scene(n: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """n points of a street-like scene (ground, two walls, a pole), metres, and intensities in 0-255."""
    rng = np.random.default_rng(seed)
    kind = rng.integers(0, 4, n)
    x = rng.uniform(-30, 30, n)
    y = np.where(kind == 1, 6.0, np.where(kind == 2, -6.0, rng.uniform(-6, 6, n)))
    z = np.where(kind == 0, -1.7, rng.uniform(-1.7, 3.0, n))
    pole = kind == 3
    x[pole], y[pole] = 4.0 + rng.normal(0, 0.1, pole.sum()), 2.0 + rng.normal(0, 0.1, pole.sum())
    xyz = np.stack([x, y, z], 1) + rng.normal(0, 0.02, (n, 3))
    return xyz.astype(np.float32), rng.integers(0, 256, n).astype(np.float32)


# --- KPConv -------------------------------------------------------------------------------------------------------

def test_kernel_points_are_the_centre_and_a_symmetric_shell():
    kp = kernel_points(15, 2.0)
    assert kp.shape == (15, 3)
    np.testing.assert_array_equal(kp[0], 0.0)
    np.testing.assert_allclose(np.linalg.norm(kp[1:], axis=1), 0.66 * 2.0)
    np.testing.assert_allclose(kp.sum(0), 0.0, atol=1e-12)  # balanced: no direction preferred
    gaps = np.linalg.norm(kp[1:, None] - kp[None, 1:], axis=-1) + np.eye(14) * 9
    assert gaps.min() > 0.5 * 0.66 * 2.0  # spread out, no two shell points close together
    other = kernel_points(7, 1.0)
    assert other.shape == (7, 3) and len(np.unique(other.round(9), axis=0)) == 7


@pytest.mark.parametrize("normalize", [True, False])
def test_kpconv_equals_a_loop_over_points_neighbours_and_kernel_points(normalize):
    g = torch.Generator().manual_seed(0)
    B, N, M, K, C, D = 2, 12, 5, 4, 3, 4
    support = torch.rand(B, N, 3, generator=g, dtype=torch.float64) * 2.0
    query = support[:, :M].clone()
    feats = torch.randn(B, C, N, generator=g, dtype=torch.float64)
    idx = knn(query, support, K)
    conv = KPConv(C, D, radius=1.0, sigma=0.6, kernel_size=15, normalize=normalize, bias=True).double()
    with torch.no_grad():
        conv.bias.copy_(torch.randn(D, generator=g))
    out = conv(query, support, feats, idx)
    kp = conv.kernel.double()
    w = conv.weight.detach().view(15, C, D)
    expected = torch.zeros(B, D, M, dtype=torch.float64)
    for b in range(B):
        for m in range(M):
            total = torch.zeros(D, dtype=torch.float64)
            reached = 0
            for i in range(K):
                j = int(idx[b, m, i])
                d = support[b, j] - query[b, m]
                any_weight = False
                for k in range(15):
                    h = max(0.0, 1.0 - float(torch.linalg.norm(d - kp[k])) / 0.6)
                    any_weight |= h > 0
                    total += h * (feats[b, :, j] @ w[k])
                reached += int(any_weight)
            divisor = max(reached, 1) if normalize else 1
            expected[b, :, m] = total / divisor + conv.bias.detach()
    torch.testing.assert_close(out, expected, rtol=1e-5, atol=1e-5)  # distances floored at 1 micrometre


def test_kpconv_ignores_neighbours_beyond_the_kernel_reach_and_refuses_bad_shapes():
    support = torch.tensor([[[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [50.0, 0.0, 0.0]]])
    conv = KPConv(2, 3, radius=1.0, sigma=0.5)
    feats = torch.randn(1, 2, 3)
    idx = torch.tensor([[[0, 1, 2]]])
    far_changed = feats.clone()
    far_changed[0, :, 2] = 1e6
    torch.testing.assert_close(conv(support[:, :1], support, feats, idx), conv(support[:, :1], support, far_changed, idx))
    with pytest.raises(ConfigError, match="support_feats"):
        conv(support[:, :1], support, torch.randn(1, 5, 3), idx)


# --- cube partition and attention ------------------------------------------------------------------------------------

def cells_of(xyz: torch.Tensor, size: float, shift: float) -> list[list[tuple[int, int, int]]]:
    return [[tuple(math.floor((float(v) + shift) / size) for v in p) for p in cloud] for cloud in xyz]


def test_cube_partition_groups_exactly_the_points_of_one_cube_and_shifting_regroups_them():
    g = torch.Generator().manual_seed(1)
    xyz = (torch.rand(2, 300, 3, generator=g) - 0.5) * 8.0
    for shift in (0.0, 1.0):
        part = cube_partition(xyz, 2.0, shift)
        cells = cells_of(xyz, 2.0, shift)
        for b in range(2):
            for i in range(0, 300, 7):
                for j in range(0, 300, 5):
                    assert (part.group[b, i] == part.group[b, j]) == (cells[b][i] == cells[b][j])
        assert not set(part.group[0].tolist()) & set(part.group[1].tolist())  # never across the batch
        centre = torch.tensor([[[(c + 0.5) * 2.0 - shift for c in cell] for cell in cloud] for cloud in cells])
        torch.testing.assert_close(part.centre, centre)
    regular, shifted = cube_partition(xyz, 2.0), cube_partition(xyz, 2.0, 1.0)
    same_r = regular.group[0, :, None] == regular.group[0, None, :]
    same_s = shifted.group[0, :, None] == shifted.group[0, None, :]
    assert (same_r & ~same_s).any() and (same_s & ~same_r).any()  # each joins pairs the other separates


def test_split_cubes_give_runs_of_at_most_max_points_inside_one_cube():
    xyz = torch.cat([torch.rand(1, 150, 3) * 0.9, torch.rand(1, 7, 3) * 0.9 + 5.0], dim=1)
    part = cube_partition(xyz, 1.0, 0.0, max_points=40)
    counts = torch.bincount(part.group[0])
    assert counts.max() <= 40 and part.group_count == 4 + 1  # 150 -> four runs of 37-38, 7 stay whole
    for gid in range(part.group_count):
        assert len(set(part.cube[0][part.group[0] == gid].tolist())) == 1
    whole = cube_partition(xyz, 1.0)
    assert whole.group_count == 2 and sorted(torch.bincount(whole.group[0]).tolist()) == [7, 150]
    xyz[0, 3, 1] = float("nan")
    with pytest.raises(ConfigError, match="NaN"):
        cube_partition(xyz, 1.0)


def reference_cube_attention(attn: CubeAttention, x: torch.Tensor, group: torch.Tensor) -> torch.Tensor:
    """softmax(q k^T / sqrt(d)) v per head over the points of each group, then the output projection."""
    B, _, C = x.shape
    h, d = attn.heads, C // attn.heads
    qkv = attn.qkv(x)
    q, k, v = qkv[..., :C], qkv[..., C:2 * C], qkv[..., 2 * C:]
    out = torch.zeros_like(x)
    for b in range(B):
        for gid in group[b].unique():
            members = (group[b] == gid).nonzero().squeeze(1)
            for head in range(h):
                cols = slice(head * d, (head + 1) * d)
                qs, ks, vs = q[b, members, cols], k[b, members, cols], v[b, members, cols]
                out[b, members, cols] = torch.softmax(qs @ ks.T / math.sqrt(d), dim=-1) @ vs
    return attn.proj(out)


@pytest.mark.parametrize("max_points", [0, 9])
def test_cube_attention_equals_the_formula_per_cube(max_points):
    torch.manual_seed(2)
    xyz = (torch.rand(2, 120, 3) - 0.5) * 6.0
    x = torch.randn(2, 120, 8, dtype=torch.float64)
    attn = CubeAttention(8, heads=2).double()
    part = cube_partition(xyz, 2.0, 1.0, max_points)
    with torch.no_grad():
        torch.testing.assert_close(attn(x, part), reference_cube_attention(attn, x, part.group), rtol=1e-10, atol=1e-10)


def test_attention_never_crosses_a_cube():
    torch.manual_seed(3)
    xyz = (torch.rand(1, 200, 3) - 0.5) * 8.0
    attn = CubeAttention(8, heads=2)
    part = cube_partition(xyz, 2.0)
    x = torch.randn(1, 200, 8)
    target = part.group[0, 0]
    inside = part.group[0] == target
    changed = x.clone()
    changed[0, inside] += torch.randn(int(inside.sum()), 8) * 5
    with torch.no_grad():
        before, after = attn(x, part), attn(changed, part)
    torch.testing.assert_close(before[0, ~inside], after[0, ~inside], rtol=0, atol=0)
    assert not torch.allclose(before[0, inside], after[0, inside])


def test_the_shifted_block_connects_neighbouring_cubes_and_the_unshifted_ablation_does_not():
    torch.manual_seed(4)
    xyz = torch.tensor([[[0.9, 0.5, 0.5], [1.1, 0.5, 0.5], [0.2, 0.5, 0.5], [1.8, 0.5, 0.5]]])  # cubes [0,1) and [1,2)
    feats = torch.randn(1, 8, 4)
    changed = feats.clone()
    changed[0, :, 1] += torch.randn(8) * 3.0  # a point of the second regular cube (not a constant: LayerNorm hides those)
    for shifted, crosses in ((True, True), (False, False)):
        sca = ShiftedCubeAttention(8, 2, cube_size=1.0, shifted=shifted).eval()
        with torch.no_grad():
            a, b = sca(xyz, feats), sca(xyz, changed)
        # point 0 shares the shifted cube [0.5, 1.5) with point 1, but no regular cube
        assert (not torch.allclose(a[0, :, 0], b[0, :, 0])) == crosses
        torch.testing.assert_close(a[0, :, 2], b[0, :, 2], rtol=0, atol=0)  # point 2: no cube shared with point 1


# --- token cross-attention -------------------------------------------------------------------------------------------

def test_token_cross_attention_in_eval_is_an_argmax_assignment_and_a_merge():
    torch.manual_seed(5)
    cross = TokenCrossAttention(6, tokens=3).double().eval()
    feats = torch.randn(2, 6, 40, dtype=torch.float64)
    with torch.no_grad():
        out = cross(feats)
        rows = cross.norm_points(feats.transpose(1, 2))
        q = cross.query(cross.norm_tokens(cross.tokens))
        logits = torch.einsum("tc,bnc->btn", q, cross.key(rows)) / math.sqrt(6)
        v = cross.value(rows)
        expected = torch.zeros(2, 3, 6, dtype=torch.float64)
        for b in range(2):
            owner = logits[b].argmax(0)
            for t in range(3):
                members = owner == t
                merged = v[b, members].sum(0) / (int(members.sum()) + 1)
                token = cross.tokens[t] + cross.proj(merged)
                expected[b, t] = token + cross.ffn(cross.norm_out(token))
    assert out.shape == (2, 3, 6)
    torch.testing.assert_close(out, expected, rtol=1e-10, atol=1e-10)


def test_training_assigns_each_point_to_one_token_with_gradients_to_the_scores():
    torch.manual_seed(6)
    cross = TokenCrossAttention(8, tokens=4).train()
    feats = torch.randn(1, 8, 50)
    logits = cross.logits(cross.norm_points(feats.transpose(1, 2)))
    assign = cross.assignment(logits)  # (B, N, T)
    assert assign.shape == (1, 50, 4) and set(assign.unique().tolist()) <= {0.0, 1.0}
    torch.testing.assert_close(assign.sum(-1), torch.ones(1, 50))
    cross(feats).square().sum().backward()
    assert cross.query.weight.grad.abs().sum() > 0 and cross.key.weight.grad.abs().sum() > 0  # straight-through
    decided = torch.zeros(1, 50, 4)
    decided[0, :, 2] = 1e4  # a gap no Gumbel noise can bridge: training agrees with eval
    torch.testing.assert_close(cross.assignment(decided), cross.eval().assignment(decided))


def test_identical_points_give_finite_tokens():
    cross = TokenCrossAttention(8, tokens=4).eval()
    sca = ShiftedCubeAttention(8, 2, cube_size=1.0).eval()
    xyz = torch.full((1, 30, 3), 2.5)
    with torch.no_grad():
        out = cross(sca(xyz, torch.ones(1, 8, 30)))
    assert torch.isfinite(out).all()


# --- the model -------------------------------------------------------------------------------------------------------

def test_intensity_scales_of_real_drivers_are_detected(real_data):
    kitti = read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")  # float 0-1
    vlp16 = read_pcd(real_data / "sensors/velodyne_vlp16.pcd")  # uint8 0-255 (nebula)
    nclt = next((real_data / "nclt").glob("*.bin"))
    hdl32 = read_nclt_bin(nclt)  # uint8
    mulran = read_pcd(real_data / "mulran_kaist03/Scans/000000.pcd")  # float, 3-20
    riverside = np.load(real_data / "sequences/riverside02_281.npz")  # Ouster, 8-bit after FAST-LIO
    livox = np.load(real_data / "sequences/hku_mb.npz")
    cases = {"kitti": (kitti.intensity, 1.0), "vlp16": (vlp16.intensity, 255.0), "nclt": (hdl32.intensity, 255.0),
             "mulran": (mulran.intensity, 255.0), "riverside": (riverside["intensity_000000"].astype(np.float32), 255.0),
             "livox": (livox["intensity_000000"].astype(np.float32), 255.0),
             # a 16-bit driver (Ouster's 0-65535): the VLP-16 values on that scale
             "16-bit": (vlp16.intensity * 257.0, 65535.0)}
    for name, (values, scale) in cases.items():
        assert intensity_full_scale(values) == scale, name
        out = normalize_intensity(values, len(values))
        assert out.dtype == np.float32 and out.min() >= 0 and out.max() <= 1, name
        np.testing.assert_allclose(out, np.clip(values / scale, 0, 1), rtol=1e-6, err_msg=name)
    # the same scene on two drivers' scales reads the same
    np.testing.assert_allclose(normalize_intensity(vlp16.intensity * 257.0, len(vlp16)),
                               normalize_intensity(vlp16.intensity, len(vlp16)), rtol=1e-6)
    stray = kitti.intensity.copy()
    stray[:10] = 200.0  # ten corrupt values in 124k cannot flip a float driver to 8-bit
    assert intensity_full_scale(stray) == 1.0
    np.testing.assert_allclose(normalize_intensity(vlp16.intensity, len(vlp16), scale=100.0),
                               np.clip(vlp16.intensity / 100.0, 0, 1))
    np.testing.assert_array_equal(normalize_intensity(None, 5), np.zeros(5, np.float32))
    with_nan = np.array([np.nan, 0.5, np.inf], np.float32)
    np.testing.assert_array_equal(normalize_intensity(with_nan, 3), [0.0, 0.5, 0.0])


def test_point_features_are_xyz_range_azimuth_elevation_and_intensity():
    xyz = np.array([[3.0, 4.0, 0.0], [0.0, -2.0, 2.0], [0.0, 0.0, 0.0], [-1.0, 0.0, -1.0]], np.float32)
    out = point_features(xyz, np.array([0.1, 0.2, 0.3, 0.4], np.float32), 10.0)
    expected = [[0.3, 0.4, 0.0, 0.5, math.atan2(4, 3) / math.pi, 0.0, 0.1],
                [0.0, -0.2, 0.2, math.sqrt(8) / 10, -0.5, 0.5, 0.2],
                [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.3],
                [-0.1, 0.0, -0.1, math.sqrt(2) / 10, 1.0, -0.5, 0.4]]
    np.testing.assert_allclose(out, expected, rtol=1e-6, atol=1e-7)


def test_stages_are_prefixes_chosen_by_a_voxel_grid_then_fps():
    p = PTNetPLTParams(input_points=2000, stage_points=[512, 128, 32, 8])
    xyz, _ = scene(2000, 7)
    perm = stage_permutation(xyz, p)
    assert sorted(perm.tolist()) == list(range(2000))
    stage1 = voxel_pick(xyz, 512, p.stage1_voxel_m, np.random.default_rng(p.sampling_seed))
    assert set(perm[:512].tolist()) == set(stage1.tolist())
    np.testing.assert_array_equal(perm[:128], stage1[fps_order(xyz[stage1], 128)])  # FPS order: later stages prefixes
    # the voxel pick spreads the points: no two stage-1 points in one 0.5 m voxel while voxels are left
    cells = np.floor(xyz[stage1] / p.stage1_voxel_m).astype(np.int64)
    assert len(np.unique(cells, axis=0)) == 512


def test_fps_candidates_run_fps_on_a_random_subset_of_the_stage_one_points():
    p = PTNetPLTParams(input_points=2000, stage_points=[512, 128, 32, 8], fps_candidates=256)
    xyz, _ = scene(2000, 10)
    perm = stage_permutation(xyz, p)
    rng = np.random.default_rng(p.sampling_seed)
    stage1 = voxel_pick(xyz, 512, p.stage1_voxel_m, rng)
    candidates = np.sort(rng.choice(stage1, 256, replace=False))
    np.testing.assert_array_equal(perm[:128], candidates[fps_order(xyz[candidates], 128)])
    assert set(perm[:512].tolist()) == set(stage1.tolist())


def test_canonical_order_is_the_lexsort_of_x_y_z_intensity_ties_included():
    rng = np.random.default_rng(11)
    for _ in range(50):
        n = int(rng.integers(1, 200))
        xyz = rng.integers(0, 4, (n, 3)).astype(np.float32)  # many ties, full duplicates too
        intensity = rng.integers(0, 3, n).astype(np.float32)
        ours, reference = canonical_order(xyz, intensity), np.lexsort((intensity, xyz[:, 2], xyz[:, 1], xyz[:, 0]))
        np.testing.assert_array_equal(np.column_stack([xyz, intensity])[ours], np.column_stack([xyz, intensity])[reference])


def test_voxel_pick_tops_up_with_other_points_when_voxels_run_out():
    xyz = np.repeat(np.array([[0.1, 0.1, 0.1], [5.0, 5.0, 5.0]], np.float32), 50, axis=0)
    chosen = voxel_pick(xyz, 20, 1.0, np.random.default_rng(0))
    assert len(chosen) == 20 == len(set(chosen.tolist()))
    assert {0, 50} <= set(chosen.tolist())  # each voxel's first point is always in
    assert len(voxel_pick(xyz[:3], 8, 1.0, np.random.default_rng(0))) == 8  # fewer points than asked: repeats


def test_to_tensors_does_not_depend_on_the_point_order():
    model = small_model()
    xyz, intensity = scene(600, 8)
    xyz[500:], intensity[550:] = xyz[:100], intensity[:50]  # padded scans repeat points: duplicates must not matter
    a = PreparedScan(xyz, intensity, 0)
    order = np.random.default_rng(9).permutation(600)
    b = PreparedScan(xyz[order], intensity[order], 0)
    ta, tb = model.to_tensors([a]), model.to_tensors([b])
    for key in ("points", "features"):
        torch.testing.assert_close(ta[key], tb[key], rtol=0, atol=0)
    assert ta["points"].shape == (1, 600, 3) and ta["features"].shape == (1, 7, 600)
    assert sorted(map(tuple, ta["points"][0].numpy().tolist())) == sorted(map(tuple, xyz.tolist()))
    np.testing.assert_allclose(ta["features"][0, :3].T.numpy(), ta["points"][0].numpy() / 80.0, rtol=1e-6)
    canonical = canonical_order(xyz, intensity)
    assert (np.diff(xyz[canonical][:, 0]) >= 0).all()
    with pytest.raises(ConfigError, match="600 points"):
        model.to_tensors([PreparedScan(xyz[:500], intensity[:500], 0)])


def test_a_real_kitti_scan_gives_a_unit_descriptor_and_every_stage_changes_it(real_data):
    torch.set_num_threads(2)
    model = load_model(load_detector_config(model="ptnet_plt", overrides={"checkpoint": "none"}), warn=lambda text: None)
    scan = read_kitti_bin(real_data / "kitti_odometry/sequences/00/velodyne/000000.bin")
    prepared = model.prepare(scan)
    assert prepared.points.shape == (20000, 3) and np.abs(prepared.points).max() > 10  # metric, not normalised
    d = model.describe([prepared])
    assert d.shape == (1, 256) and np.isfinite(d).all()
    assert abs(float(np.linalg.norm(d)) - 1.0) < 1e-5
    inputs = model.to_tensors([prepared])
    with torch.no_grad():
        for s, head in enumerate(model.network.heads):
            saved = head.weight.clone()
            head.weight.zero_()
            changed = model.embed(inputs)[0].numpy()
            head.weight.copy_(saved)
            assert not np.allclose(changed, d[0], atol=1e-4), f"stage {s + 1} does not reach the descriptor"


def test_parameters_and_the_paper_file():
    model = small_model()
    assert 50_000 <= model.parameter_count <= 2_600_000
    paper = load_detector_config(params_file=REPO / "config/ptnet_plt_paper.yaml", overrides={"checkpoint": "none"})
    assert paper.model_params["stage_points"][0] == paper.preprocessing.num_points == 20000
    for values, message in (({"tokens": [8, 4, 2]}, "one value per stage"), ({"stage_dims": [64, 64, 64, 32]}, "add up"),
                            ({"heads": [3, 2, 4, 8]}, "divide"), ({"stage_points": [4096, 8192, 256, 64]}, "non-increasing")):
        with pytest.raises(ConfigError, match=message):
            PTNetPLTParams.from_dict("ptnet_plt", values)
    with pytest.raises(ConfigError, match="normalize: false"):
        load_model(load_detector_config(model="ptnet_plt", overrides={"checkpoint": "none", "preprocessing.normalize": True}))
