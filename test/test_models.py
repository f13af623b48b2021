"""The contract every registered learned model keeps, on real simulated scans (camera images for MMDF):
descriptor shape and size, parameter count, checkpoint size, determinism, point-order invariance, finite output
for degenerate scans, a checkpoint round trip, and a few optimiser steps that lower a triplet loss."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from lpr_core.config import load_detector_config
from lpr_core.models import REGISTRY, available, load_model, model_class
from lpr_core.models.torch_model import AUTO_VIEW_CHOICES, AUTO_VIEWS, TorchDescriptorModel
from lpr_core.scan import CameraFrame, Scan

# descriptor size, and the parameter-count range (the paper's where published; else what a <= 10 MB checkpoint holds)
EXPECTED = {
    "fgf_net": (256, 200_000, 250_000),
    "mmdf": (128, 100_000, 2_600_000),
    "gcp_net": (256, 100_000, 2_600_000),
    "mpoe_net": (256, 100_000, 2_600_000),
    "ptnet_plt": (256, 50_000, 2_600_000),
}
CHECKPOINT_LIMIT_BYTES = 10 * 1024 * 1024
SHIPPED = ("fgf_net", "mmdf", "gcp_net", "ptnet_plt", "mpoe_net")  # each network has a trained checkpoint in checkpoints/
LEARNED = [name for name in REGISTRY if name in available() and model_class(name).needs_checkpoint]


def test_every_network_of_the_papers_is_registered():
    assert set(EXPECTED) | {"scan_context"} == set(REGISTRY)


@pytest.fixture(scope="module")
def sim_scans() -> list[Scan]:
    """Four simulated HDL-64 scans with camera images: 0 and 1 a metre apart, 2 and 3 far from both."""
    from lpr_core.sim import SimConfig, simulate_drive

    drive = simulate_drive(SimConfig(seed=5, scans=120, sensor="hdl64", camera=True))
    return [drive.frame(i).scan for i in (0, 1, 60, 61)]


def model_of(name: str) -> TorchDescriptorModel:
    config = load_detector_config(model=name, overrides={"checkpoint": "none", "distance_threshold": 1.0})
    return load_model(config, warn=lambda text: None)


@pytest.fixture(scope="module", params=LEARNED)
def model(request) -> TorchDescriptorModel:
    torch.set_num_threads(2)
    return model_of(request.param)


def test_descriptor_shape_size_and_parameter_count(model, sim_scans, tmp_path):
    dim, low, high = EXPECTED[model.name]
    assert model.descriptor_shape == (dim,) and model.key_dim == dim
    assert low <= model.parameter_count <= high, f"{model.name}: {model.parameter_count:,} parameters"
    out = model.describe([model.prepare(s) for s in sim_scans[:2]])
    assert out.shape == (2, dim) and out.dtype == np.float32 and np.isfinite(out).all()
    model.save_checkpoint(tmp_path / "w.pt")
    assert (tmp_path / "w.pt").stat().st_size <= CHECKPOINT_LIMIT_BYTES


def test_the_same_scan_gives_the_same_descriptor_whatever_the_batch_and_point_order(model, sim_scans):
    prepared = [model.prepare(s) for s in sim_scans[:3]]
    batch = model.describe(prepared)
    again = model.describe([prepared[1]])[0]
    np.testing.assert_allclose(again, batch[1], rtol=1e-4, atol=1e-5)
    shuffled = model.prepare(sim_scans[1])
    order = np.random.default_rng(3).permutation(len(shuffled.points))
    shuffled.points = shuffled.points[order]
    if shuffled.intensity is not None:
        shuffled.intensity = shuffled.intensity[order]
    scale = float(np.linalg.norm(batch[1])) or 1.0
    assert np.linalg.norm(model.describe([shuffled])[0] - batch[1]) <= 1e-3 * scale


def degenerate_scans(camera: CameraFrame | None) -> dict[str, Scan]:
    same = Scan(np.tile(np.array([[5.0, 1.0, 0.5]], np.float32), (5000, 1)), stamp_ns=1, intensity=np.ones(5000, np.float32),
                camera=camera)
    few = Scan(np.random.default_rng(0).uniform(-10, 10, (10, 3)).astype(np.float32), stamp_ns=2,
               intensity=np.zeros(10, np.float32), camera=camera)
    behind = Scan(np.random.default_rng(1).uniform([-40, -5, -1], [-5, 5, 2], (3000, 3)).astype(np.float32), stamp_ns=3,
                  intensity=np.ones(3000, np.float32), camera=camera)  # behind the camera: nothing in view
    return {"all points equal": same, "10 points": few, "no point in the camera's view": behind}


def test_degenerate_scans_give_finite_descriptors(model, sim_scans):
    for what, scan in degenerate_scans(sim_scans[0].camera).items():
        prepared = model.prepare(scan)
        assert len(prepared.points) == model.input_points, what
        out = model.describe([prepared])
        assert np.isfinite(out).all(), f"{model.name}: {what}"


def test_a_checkpoint_round_trip_restores_the_descriptors(model, sim_scans, tmp_path):
    prepared = [model.prepare(s) for s in sim_scans[:2]]
    before = model.describe(prepared)
    model.save_checkpoint(tmp_path / f"{model.name}.pt", {"distance_threshold": 0.5})
    fresh = load_model(load_detector_config(model=model.name, overrides={"checkpoint": str(tmp_path / f"{model.name}.pt")}))
    np.testing.assert_array_equal(fresh.describe(prepared), before)
    assert fresh.calibrated_threshold == 0.5


def test_a_few_optimiser_steps_lower_a_triplet_loss(sim_scans):
    for name in LEARNED:
        model = model_of(name)
        net = model.network.train()
        prepared = [model.prepare(s) for s in sim_scans]  # anchors 0 and 2, positives 1 and 3
        inputs = model.to_tensors(prepared)
        optimiser = torch.optim.Adam(net.parameters(), lr=1e-3)

        def loss(model: TorchDescriptorModel = model, inputs: dict = inputs) -> torch.Tensor:
            """A soft triplet loss: never exactly zero, so it can always be lowered."""
            d = model.embed(inputs)
            positive = (d[0] - d[1]).norm() + (d[2] - d[3]).norm()
            negative = (d[0] - d[2]).norm() + (d[1] - d[3]).norm()
            scale = d.norm(dim=1).mean().detach() + 1e-6
            return torch.nn.functional.softplus((positive - negative) / scale)

        first = float(loss())
        for _ in range(8):
            optimiser.zero_grad()
            value = loss()
            value.backward()
            optimiser.step()
        assert math.isfinite(first) and float(loss()) < first, name


def test_yaw_views_2_gives_a_scan_turned_half_round_about_the_sensor_its_descriptor(sim_scans):
    """A street driven the other way: the same place seen by a sensor turned 180 degrees. PTNet-PLT's descriptor
    depends on the heading (its inputs are x, y, theta; its cubes are axis-aligned); with yaw_views 2 the turned
    scan describes nearly as the original, closer than another place, and the database digest changes with it."""
    from dataclasses import replace

    scan, far = sim_scans[0], sim_scans[2]
    turned = replace(scan, points=scan.points * np.array([-1.0, -1.0, 1.0], np.float32), camera=None)
    gaps = {}
    for views in (1, 2):
        config = load_detector_config(model="ptnet_plt", overrides={"checkpoint": "none", "yaw_views": views,
                                                                    "distance_threshold": 1.0})
        m = load_model(config, warn=lambda text: None)
        d = m.describe([m.prepare(s) for s in (scan, turned, replace(far, camera=None))])
        gaps[views] = (float(np.linalg.norm(d[0] - d[1])), float(np.linalg.norm(d[0] - d[2])), m.schema_digest())
        assert np.allclose(np.linalg.norm(d, axis=1), 1.0, atol=1e-5)  # still unit descriptors (L2 threshold)
    assert gaps[2][0] < 0.25 * gaps[1][0], gaps
    assert gaps[2][0] < gaps[2][1], gaps  # the turned scan is nearer than another place
    assert gaps[1][2] != gaps[2][2]  # a database built with one yaw_views is refused under the other


def test_trying_a_yaw_views_count_gives_its_schema_and_threshold_and_then_the_count_before():
    """yaw_views 0 looks at what each count it may choose would be (the detector's start-up check, a saved database's
    schema) without choosing: the model is as set to that count inside the block and back at 0 after, also when
    the block raises."""
    config = load_detector_config(model="fgf_net", overrides={"yaw_views": 0})
    model = load_model(config, warn=lambda text: None)
    digests = {}
    for views in AUTO_VIEW_CHOICES:
        fixed = load_model(load_detector_config(model="fgf_net", overrides={"yaw_views": views}), warn=lambda text: None)
        with model.trying_yaw_views(views):
            digests[views] = model.schema_digest()
            assert model.calibrated_threshold == pytest.approx(fixed.calibrated_threshold)
        assert digests[views] == fixed.schema_digest()
        assert model.yaw_views == AUTO_VIEWS and model.yaw_views_setting == AUTO_VIEWS
    assert digests[1] != digests[2]
    with pytest.raises(RuntimeError, match="inside"), model.trying_yaw_views(2):
        raise RuntimeError("inside")
    assert model.yaw_views == AUTO_VIEWS


@pytest.mark.parametrize("name", ["mmdf", "scan_context"])
def test_yaw_views_is_refused_where_it_cannot_apply(name):
    from lpr_core.errors import ConfigError

    with pytest.raises(ConfigError, match=f"yaw_views 2 does not apply to model {name}"):
        load_detector_config(model=name, overrides={"yaw_views": 2, "checkpoint": "none"})


def test_lpr_models_json_lists_each_networks_shipped_checkpoint_and_the_node_loads_it(capsys, sim_scans):
    """`checkpoint: ""` is the shipped, trained checkpoint: other weights than the untrained ones, its sidecar's
    calibrated threshold, the command that made it and its validation figures beside the untrained network's."""
    import json
    from pathlib import Path

    from lpr_ros.cli import main

    assert main(["models", "--json"]) == 0
    rows = {row["name"]: row for row in json.loads(capsys.readouterr().out)}
    assert rows["scan_context"]["checkpoint"] is None  # training-free
    for name in SHIPPED:
        path = Path(rows[name]["checkpoint"])
        assert path.is_file() and path.stat().st_size <= CHECKPOINT_LIMIT_BYTES, f"{name}: {path}"
        sidecar = json.loads(Path(f"{path}.json").read_text())
        assert sidecar["training"]["command"].startswith(f"lpr train --model {name} ")
        assert all(spec.startswith("sim:") for spec in sidecar["training"]["data"])  # simulated data only (licences)
        assert sidecar["training"]["steps"] > 0 and np.isfinite(sidecar["metrics"]["val_recall_at_1"])
        shipped = load_model(load_detector_config(model=name), warn=lambda text: None)
        setting = shipped.yaw_views_setting  # 0 (by the field of view) chooses 1 or 2: each needs its threshold
        for views in AUTO_VIEW_CHOICES if setting == AUTO_VIEWS else (setting,):
            calibrated = (sidecar.get("distance_thresholds") or {}).get(str(views), sidecar["distance_threshold"])
            with shipped.trying_yaw_views(views):
                assert shipped.calibrated_threshold == pytest.approx(calibrated), f"{name} at yaw_views {views}"
        assert shipped.yaw_views == setting
        scans = [shipped.prepare(s) for s in sim_scans[:1]]
        assert not np.allclose(shipped.describe(scans), model_of(name).describe(scans), atol=1e-4), f"{name}: untrained"
