"""The learned-model interface (TorchDescriptorModel) with a small real network: batching, determinism,
checkpoints that load only into the model, parameters and preprocessing they were trained for."""

from __future__ import annotations

import pickle
from dataclasses import dataclass

import numpy as np
import pytest
import torch

from lpr_core.errors import ConfigError
from lpr_core.io.readers import read_kitti_bin
from lpr_core.models.base import ModelParams
from lpr_core.models.torch_model import TorchDescriptorModel
from lpr_core.preprocess import PreprocessConfig, Preprocessor
from lpr_core.scan import Scan


@dataclass(frozen=True)
class PointNetParams(ModelParams):
    width: int = 32
    dim: int = 16


class PointNetGeM(TorchDescriptorModel):
    """A shared per-point MLP and GeM pooling: the smallest real global-descriptor network."""

    name = "pointnet_gem_test"
    Params = PointNetParams

    @property
    def descriptor_dim(self) -> int:
        return self.params.dim

    def build_network(self) -> torch.nn.Module:
        p = self.params
        return _Net(p.width, p.dim)


class _Net(torch.nn.Module):
    def __init__(self, width: int, dim: int) -> None:
        super().__init__()
        self.mlp = torch.nn.Sequential(torch.nn.Linear(3, width), torch.nn.ReLU(), torch.nn.Linear(width, dim))
        self.p = torch.nn.Parameter(torch.tensor(3.0))

    def forward(self, points: torch.Tensor) -> torch.Tensor:
        f = torch.nn.functional.softplus(self.mlp(points)).clamp(min=1e-6)
        g = f.pow(self.p).mean(dim=1).pow(1.0 / self.p)  # GeM over points
        return torch.nn.functional.normalize(g, dim=1)


PRE = PreprocessConfig(max_range_m=50.0, sampling="random", num_points=1024, normalize=True)


@pytest.fixture
def prepared(real_data):
    files = sorted((real_data / "kitti_odometry/sequences").glob("*/velodyne/000000.bin"))
    return [Preprocessor(PRE)(read_kitti_bin(f)) for f in files]


def trained_model(tmp_path, seed: int = 0) -> tuple[PointNetGeM, str]:
    """A model whose weights stand in for trained ones (drawn from `seed`), saved as a checkpoint."""
    model = PointNetGeM(PointNetParams(), PRE)
    generator = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for p in model.network.parameters():
            p.copy_(torch.randn(p.shape, generator=generator) * 0.5)
    path = tmp_path / f"pointnet_{seed}.pt"
    model.save_checkpoint(path, {"training_data": "none (random weights)", "metrics": {"ar1": 0.0}})
    return model, str(path)


def test_without_weights_a_learned_model_refuses_to_describe(prepared):
    model = PointNetGeM(PointNetParams(), PRE)
    with pytest.raises(ConfigError, match="no weights loaded"):
        model.describe(prepared[:1])


def test_untrained_weights_are_the_same_on_every_run_and_enter_the_schema(tmp_path, prepared):
    first, second = PointNetGeM(PointNetParams(), PRE), PointNetGeM(PointNetParams(), PRE)
    first.use_untrained_weights()
    second.use_untrained_weights()
    np.testing.assert_array_equal(first.describe(prepared), second.describe(prepared))
    _, path = trained_model(tmp_path)
    second.load_checkpoint(path)
    assert first.schema_digest() != second.schema_digest()  # a database of other weights is refused


def test_batched_descriptors_equal_one_by_one_and_ignore_point_order(tmp_path, prepared):
    model, _ = trained_model(tmp_path)
    batch = model.describe(prepared)
    assert batch.shape == (len(prepared), 16) and batch.dtype == np.float32 and np.isfinite(batch).all()
    singles = np.concatenate([model.describe([p]) for p in prepared])
    np.testing.assert_allclose(batch, singles, atol=1e-6)
    shuffled = prepared[0]
    shuffled.points = shuffled.points[np.random.default_rng(1).permutation(len(shuffled.points))]
    np.testing.assert_allclose(model.describe([shuffled])[0], batch[0], atol=1e-5)
    assert model.key(batch).shape == (len(prepared), model.key_dim)


def test_a_checkpoint_restores_the_same_descriptors(tmp_path, prepared):
    model, path = trained_model(tmp_path, seed=0)
    fresh = PointNetGeM(PointNetParams(), PRE)
    fresh.load_checkpoint(path)
    np.testing.assert_array_equal(fresh.describe(prepared), model.describe(prepared))
    other, _ = trained_model(tmp_path, seed=1)
    assert not np.allclose(other.describe(prepared), model.describe(prepared))


def test_checkpoints_of_other_parameters_or_preprocessing_are_refused(tmp_path):
    _, path = trained_model(tmp_path)
    with pytest.raises(ConfigError, match="parameters"):
        PointNetGeM(PointNetParams(width=64), PRE).load_checkpoint(path)
    with pytest.raises(ConfigError, match="preprocessing"):
        PointNetGeM(PointNetParams(), PreprocessConfig(max_range_m=30.0)).load_checkpoint(path)


def test_files_that_are_not_state_dicts_are_refused_without_unpickling_them(tmp_path):
    _, path = trained_model(tmp_path)

    class Payload:
        def __reduce__(self):
            return (print, ("unpickled!",))

    evil = tmp_path / "evil.pt"
    evil.write_bytes(pickle.dumps(Payload()))
    (tmp_path / "evil.pt.json").write_text((tmp_path / "pointnet_0.pt.json").read_text())
    with pytest.raises(ConfigError, match="not a state dict"):
        PointNetGeM(PointNetParams(), PRE).load_checkpoint(evil)
    with open(path, "r+b") as f:
        f.truncate(100)
    with pytest.raises(ConfigError, match="not a state dict"):
        PointNetGeM(PointNetParams(), PRE).load_checkpoint(path)
    with pytest.raises(ConfigError, match="no sidecar"):
        PointNetGeM(PointNetParams(), PRE).load_checkpoint(tmp_path / "missing.pt")


def test_degenerate_scans_give_finite_descriptors(tmp_path):
    model, _ = trained_model(tmp_path)
    same = Preprocessor(PRE)(Scan(np.ones((10, 3), np.float32), stamp_ns=1))
    assert np.isfinite(model.describe([same])).all()


def test_cuda_is_refused_clearly_where_there_is_none():
    if torch.cuda.is_available():
        pytest.skip("this machine has CUDA")
    with pytest.raises(ConfigError, match="no CUDA device"):
        PointNetGeM(PointNetParams(), PRE, device="cuda")
