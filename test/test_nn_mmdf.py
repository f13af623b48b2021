"""MMDF's fusion blocks against direct loops and formulas: bilinear sampling at projected pixels, the weight-map
fusion, masking of points not in view, resizing of camera images of any size; projection of real KITTI scans."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import torch

from lpr_core.camera import project
from lpr_core.config import load_detector_config
from lpr_core.errors import ConfigError, MessageFormatError
from lpr_core.io.readers import kitti_camera, read_kitti_bin, read_kitti_calib
from lpr_core.models import load_model
from lpr_core.models.mmdf import MMDF, ConvBlock
from lpr_core.nn.fusion import (
    PointImageFusion,
    normalize_image,
    project_to_input,
    resize_image,
    rgb_array,
    sample_image_features,
)
from lpr_core.preprocess import Preprocessor
from lpr_core.scan import CameraFrame, Scan


def bilinear_loop(feature_map: np.ndarray, u: float, v: float) -> np.ndarray:
    """The C features of a C x H x W map at pixel (u, v) (pixel centres at integers), zero outside the map."""
    _, height, width = feature_map.shape
    u0, v0 = int(np.floor(u)), int(np.floor(v))
    out = np.zeros(feature_map.shape[0])
    for dv in (0, 1):
        for du in (0, 1):
            x, y = u0 + du, v0 + dv
            weight = (1 - abs(u - x)) * (1 - abs(v - y))
            if 0 <= x < width and 0 <= y < height:
                out += weight * feature_map[:, y, x]
    return out


def test_sampling_equals_bilinear_interpolation_written_out():
    gen = torch.Generator().manual_seed(0)
    maps = torch.randn(2, 5, 7, 9, generator=gen, dtype=torch.float64)
    pixels = torch.rand(2, 40, 2, generator=gen, dtype=torch.float64) * torch.tensor([10.0, 8.0]) - 0.75  # some off the map
    valid = torch.rand(2, 40, generator=gen) > 0.2
    got = sample_image_features(maps, pixels, valid)
    for b in range(2):
        for n in range(40):
            u, v = pixels[b, n].tolist()
            want = bilinear_loop(maps[b].numpy(), u, v) if valid[b, n] else np.zeros(5)
            np.testing.assert_allclose(got[b, :, n].numpy(), want, atol=1e-12)


def test_sampling_pixels_of_a_larger_image_reads_the_same_place_of_a_smaller_map():
    gen = torch.Generator().manual_seed(1)
    fmap = torch.randn(1, 3, 6, 8, generator=gen, dtype=torch.float64)
    pixels = torch.rand(1, 30, 2, generator=gen, dtype=torch.float64) * torch.tensor([32.0, 24.0]) - 0.5  # a 32 x 24 image
    valid = torch.ones(1, 30, dtype=torch.bool)
    got = sample_image_features(fmap, pixels, valid, size_hw=(24, 32))
    for n in range(30):
        u, v = ((pixels[0, n] + 0.5) / 4.0 - 0.5).tolist()  # the same point in the 8 x 6 map's pixels
        np.testing.assert_allclose(got[0, :, n].numpy(), bilinear_loop(fmap[0].numpy(), u, v), atol=1e-12)


def test_points_not_in_view_get_no_image_feature_and_never_fail():
    fmap = torch.ones(1, 4, 5, 5)
    pixels = torch.tensor([[[2.0, 2.0], [1e30, -1e30], [float("nan"), 1.0], [float("inf"), 0.0], [2.0, 2.0]]])
    valid = torch.tensor([[True, True, True, True, False]])
    got = sample_image_features(fmap, pixels, valid)
    assert torch.isfinite(got).all()
    np.testing.assert_allclose(got[0, :, 0].numpy(), 1.0)  # in view, inside the map
    np.testing.assert_array_equal(got[0, :, 1:].numpy(), 0.0)  # far off the map, not finite, or masked

    torch.manual_seed(0)
    fusion = PointImageFusion(6, 4, 6).eval()
    point_feats = torch.randn(1, 6, 5)
    fused = fusion(point_feats, got)
    alone = fusion(point_feats, torch.zeros_like(got))  # what a point with no image feature gets
    torch.testing.assert_close(fused[..., 1:], alone[..., 1:])
    assert not torch.allclose(fused[..., 0], alone[..., 0])


def test_fusion_equals_the_weight_map_formula_per_point():
    torch.manual_seed(2)
    fusion = PointImageFusion(6, 4, 5).double()
    bn = fusion.fuse[1]
    with torch.no_grad():
        bn.running_mean.uniform_(-1, 1)
        bn.running_var.uniform_(0.5, 2)
        bn.weight.uniform_(0.5, 2)
        bn.bias.uniform_(-1, 1)
    fusion.eval()
    fp, fip = torch.randn(2, 6, 7, dtype=torch.float64), torch.randn(2, 4, 7, dtype=torch.float64)
    got = fusion(fp, fip)
    mu, b_mu = fusion.point_fc.weight[0, :, 0].detach().numpy(), float(fusion.point_fc.bias.detach()[0])
    nu = fusion.image_fc.weight[0, :, 0].detach().numpy()
    conv = fusion.fuse[0].weight[:, :, 0].detach().numpy()
    gamma, beta = bn.weight.detach().numpy(), bn.bias.detach().numpy()
    mean, var = bn.running_mean.numpy(), bn.running_var.numpy()
    for b in range(2):
        for n in range(7):
            p, i = fp[b, :, n].numpy(), fip[b, :, n].numpy()
            w = 1.0 / (1.0 + np.exp(-(mu @ p + b_mu + nu @ i)))
            z = conv @ np.concatenate([p, w * i])
            want = np.maximum((z - mean) / np.sqrt(var + bn.eps) * gamma + beta, 0.0)
            np.testing.assert_allclose(got[b, :, n].detach().numpy(), want, rtol=1e-10, atol=1e-12)
    last = PointImageFusion(6, 4, None).eval()
    out = last(fp.float(), fip.float())
    assert out.shape == (2, 10, 7) and last.out_channels == 10
    torch.testing.assert_close(out[:, :6], fp.float())


def test_the_image_block_is_conv_bn_relu_in_training_and_with_the_bn_folded_in_eval():
    torch.manual_seed(3)
    block = ConvBlock(3, 8).double()
    reference = torch.nn.Sequential(block.conv, block.bn, torch.nn.ReLU())
    x = torch.randn(2, 3, 6, 10, dtype=torch.float64)
    torch.testing.assert_close(block(x), reference(x))  # training: batch statistics (and running stats updated)
    block.eval()
    with torch.no_grad():
        block.bn.weight.uniform_(0.5, 2)
        block.bn.bias.uniform_(-1, 1)
    out = block(x)
    assert out.shape == (2, 8, 6, 10)  # constant resolution
    torch.testing.assert_close(out, reference(x))


def test_images_of_any_size_are_resized_and_the_same_size_is_kept():
    rng = np.random.default_rng(0)
    image = rng.integers(0, 256, (375, 1242, 3), dtype=np.uint8)
    resized = resize_image(image, (96, 320))
    assert resized.shape == (3, 96, 320) and resized.dtype == torch.uint8
    np.testing.assert_array_equal(resize_image(image, (375, 1242)).permute(1, 2, 0).numpy(), image)
    small = resize_image(image[:40, :50], (96, 320))  # smaller than the input: upsampled, not refused
    assert small.shape == (3, 96, 320)
    grey = rgb_array(image[:, :, 0])
    assert grey.shape == (375, 1242, 3) and (grey[:, :, 2] == image[:, :, 0]).all()
    assert rgb_array(np.dstack([image, image[:, :, :1]])).shape == (375, 1242, 3)  # RGBA: alpha dropped
    with pytest.raises(MessageFormatError, match="uint8"):
        rgb_array(image.astype(np.float32))
    with pytest.raises(MessageFormatError, match="shape"):
        rgb_array(image[:, :, :2])
    normalised = normalize_image(resized[None])
    assert normalised.dtype == torch.float32 and normalised.shape == (1, 3, 96, 320)


def test_pixels_in_a_resized_image_see_what_the_original_pixels_see():
    """A linear colour ramp survives bilinear resizing: a point samples the same value before and after."""
    height, width = 375, 1242
    vv, uu = np.mgrid[0:height, 0:width]
    ramp = np.round(np.dstack([uu * 200.0 / width, vv * 200.0 / height, np.full_like(uu, 50.0)])).astype(np.uint8)
    K = np.array([[700.0, 0.0, 610.0], [0.0, 700.0, 180.0], [0.0, 0.0, 1.0]])
    camera = CameraFrame(ramp, K)  # camera at the LiDAR, optical axes
    rng = np.random.default_rng(1)
    points = np.column_stack([rng.uniform(-8, 8, 500), rng.uniform(-2, 2, 500), rng.uniform(5, 30, 500)])
    uv, valid = project_to_input(points, camera, (height, width))
    small_uv, small_valid = project_to_input(points, camera, (96, 320))
    np.testing.assert_array_equal(valid, small_valid)
    full = torch.from_numpy(ramp).permute(2, 0, 1)[None].double()
    small = resize_image(ramp, (96, 320))[None].double()
    ok = torch.from_numpy(valid)[None]
    original = sample_image_features(full, torch.from_numpy(uv)[None].double(), ok)
    resized = sample_image_features(small, torch.from_numpy(small_uv)[None].double(), ok)
    # interior points (a 5-pixel margin: the antialiasing filter reaches the border there); 8-bit rounding
    inner = valid & (uv[:, 0] > 20) & (uv[:, 0] < width - 20) & (uv[:, 1] > 20) & (uv[:, 1] < height - 20)
    assert inner.sum() > 100
    np.testing.assert_allclose(resized[0][:2, inner].numpy(), original[0][:2, inner].numpy(), atol=1.5)
    # the same projection with intrinsics scaled to the small image (pixel centres at integers)
    sx, sy = 320 / width, 96 / height
    K_small = np.array([[700.0 * sx, 0, (610.0 + 0.5) * sx - 0.5], [0, 700.0 * sy, (180.0 + 0.5) * sy - 0.5], [0, 0, 1]])
    direct, _ = project(points, CameraFrame(np.zeros((96, 320, 3), np.uint8), K_small))
    np.testing.assert_allclose(small_uv[valid], direct[valid], atol=1e-3)


@pytest.fixture(scope="module")
def mmdf() -> MMDF:
    torch.set_num_threads(2)
    config = load_detector_config(model="mmdf", overrides={"checkpoint": "none", "distance_threshold": 1.0})
    return load_model(config, warn=lambda text: None)


@pytest.fixture(scope="module")
def sim_scan() -> Scan:
    from lpr_core.sim import SimConfig, simulate_drive

    return simulate_drive(SimConfig(seed=0, scans=2, sensor="hdl64", camera=True)).frame(0).scan


def test_to_tensors_projects_the_metric_points_and_resizes_the_image(mmdf, sim_scan):
    prepared = mmdf.prepare(sim_scan)
    assert len(prepared.points) == 5000 and np.abs(prepared.points).max() <= 1.0  # normalised
    inputs = mmdf.to_tensors([prepared])
    assert inputs["image"].shape == (1, 3, 96, 320) and inputs["pixels"].shape == (1, 5000, 2)
    assert inputs["valid"].all()  # cropped to the camera's view
    metric = Preprocessor(replace(mmdf.preprocessing, normalize=False))(sim_scan)  # same seed: the same points in metres
    np.testing.assert_allclose(prepared.points * prepared.scale + prepared.offset, metric.points, atol=1e-4)
    want, _ = project_to_input(metric.points, sim_scan.camera, (96, 320))
    np.testing.assert_allclose(inputs["pixels"][0].numpy(), want, atol=1e-3)
    # the same camera at half resolution (intrinsics scaled): the model input is the same size, the pixels the same
    cam = sim_scan.camera
    half = resize_image(cam.image, (cam.height // 2, cam.width // 2)).permute(1, 2, 0).numpy()
    sx, sy = (cam.width // 2) / cam.width, (cam.height // 2) / cam.height
    K = cam.K.copy()
    K[0, 0], K[0, 2], K[1, 1], K[1, 2] = K[0, 0] * sx, (K[0, 2] + 0.5) * sx - 0.5, K[1, 1] * sy, (K[1, 2] + 0.5) * sy - 0.5
    prepared.camera = replace(cam, image=half, K=K)
    again = mmdf.to_tensors([prepared])
    assert again["image"].shape == (1, 3, 96, 320)
    np.testing.assert_allclose(again["pixels"].numpy(), inputs["pixels"].numpy(), atol=1e-3)
    np.testing.assert_array_equal(again["valid"].numpy(), inputs["valid"].numpy())
    assert np.isfinite(mmdf.describe([prepared])).all()


def test_a_scan_with_nothing_in_view_is_described_with_every_point_masked(mmdf, sim_scan):
    behind = Scan(np.random.default_rng(1).uniform([-40, -5, -1], [-5, 5, 2], (3000, 3)).astype(np.float32), stamp_ns=3,
                  camera=sim_scan.camera)
    prepared = mmdf.prepare(behind)
    inputs = mmdf.to_tensors([prepared])
    assert len(prepared.points) == 5000 and not inputs["valid"].any()
    assert np.isfinite(mmdf.describe([prepared])).all()
    with pytest.raises(ConfigError, match="camera image"):
        mmdf.prepare(replace(behind, camera=None))


def test_mmdf_refuses_points_outside_the_camera_view():
    with pytest.raises(ConfigError, match="crop_to_camera"):
        load_detector_config(model="mmdf", overrides={"checkpoint": "none", "preprocessing.crop_to_camera": False})
    with pytest.raises(ConfigError, match="same, non-zero length"):
        load_detector_config(model="mmdf", overrides={"checkpoint": "none", "mmdf.image_widths": [16, 32]})


def test_kitti_points_land_where_the_calibration_puts_them(real_data, mmdf):
    """Real KITTI object frames: project() with kitti_camera() equals the devkit's P2 R0_rect Tr_velo_to_cam, and
    the points land on the image the way the scene lies: left of the car on the left, the ground below the horizon."""
    root = real_data / "kitti_object"
    from PIL import Image

    for frame in ("000000", "000001", "000002"):
        scan = read_kitti_bin(root / "velodyne" / f"{frame}.bin")
        calib = read_kitti_calib(root / "calib" / f"{frame}.txt")
        image = np.asarray(Image.open(root / "image_2" / f"{frame}.png").convert("RGB"))
        K, T = kitti_camera(calib)
        camera = CameraFrame(image, K, np.zeros(5), T)
        uv, valid = project(scan.points, camera)
        homogeneous = np.column_stack([scan.points, np.ones(len(scan.points))]).T
        R0 = np.eye(4)
        R0[:3, :3] = calib["R0_rect"]
        Tr = np.vstack([calib["Tr_velo_to_cam"], [0, 0, 0, 1]])
        devkit = calib["P2"] @ R0 @ Tr @ homogeneous
        in_front = devkit[2] > 0.1
        np.testing.assert_allclose(uv[in_front], (devkit[:2, in_front] / devkit[2, in_front]).T, atol=1e-2)
        x, y, z = scan.points[valid].T
        assert 0.10 < valid.mean() < 0.25, frame  # the front camera's ~90 degrees of the 360-degree sweep
        assert (x > 0).all()  # in view means ahead
        u, v = uv[valid].T
        side = np.abs(y) > 2.0
        assert np.mean((u[side] < K[0, 2]) == (y[side] > 0)) > 0.99  # LiDAR +y (left) is image left
        ground = (z < -1.5) & (x > 5.0)
        assert ground.sum() > 1000 and np.mean(v[ground] > K[1, 2]) > 0.99  # the road lies below the horizon
        assert v.min() > 0.2 * camera.height  # the HDL-64 sees at most 2 degrees up: no point in the sky rows

        scan.camera, scan.stamp_ns = camera, 1
        prepared = mmdf.prepare(scan)
        inputs = mmdf.to_tensors([prepared])
        assert inputs["valid"].all() and inputs["image"].shape == (1, 3, 96, 320)
        pixels = inputs["pixels"][0].numpy()
        assert (pixels >= -0.5).all() and (pixels[:, 0] < 320).all() and (pixels[:, 1] < 96).all()  # on the image
        assert np.isfinite(mmdf.describe([prepared])).all()
