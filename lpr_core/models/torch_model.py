"""What the learned models share: batched torch inference on CPU or CUDA, one batching path, and checkpoints.

`views_of(batch)` gives the scans the network takes (each scan as `network_scan` makes it, then its turned copies),
`to_tensors(scans)` their keyword inputs; training and inference both go through `embed_views`, which calls both,
so their inputs cannot drift. `embed(inputs)` runs the network.

A checkpoint is a state dict (`torch.load(..., weights_only=True)`: nothing is unpickled) plus a JSON sidecar
`<file>.json` naming the model, its parameters, its preprocessing, and how it was trained (command, commit, data,
steps, seed, wall time, validation figures, the calibrated distance_threshold). A checkpoint of another model,
other parameters or another preprocessing is refused with a message naming the difference. The sha256 of the
state-dict file becomes part of the keyframe database's schema digest, so a database built with other weights is
refused. `checkpoint: none` gives untrained weights, initialised from a fixed seed so they are reproducible.
"""

from __future__ import annotations

import hashlib
import json
import pickle
from abc import abstractmethod
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import asdict
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
import torch

from lpr_core.errors import ConfigError
from lpr_core.files import atomic_write, atomic_write_text
from lpr_core.geometry import azimuth_coverage_deg
from lpr_core.models.base import DescriptorModel, ModelParams, l2_distance
from lpr_core.preprocess import PreparedScan, PreprocessConfig, turned_about_sensor

UNTRAINED = "none"  # the checkpoint value that asks for untrained weights
INIT_SEED = 0  # untrained weights are drawn from this seed: the same on every run
AUTO_VIEWS = 0  # yaw_views 0: chosen by the sensor's field of view (views_for_field_of_view)
NARROW_FOV_DEG = 180.0  # a sensor seeing less azimuth than this gains nothing from the scan turned 180 degrees
AUTO_VIEW_CHOICES = (1, 2)  # what yaw_views 0 can become: a checkpoint needs a threshold for each


def torch_device(name: str) -> torch.device:
    """A torch device from a parameter value, refusing CUDA where there is none."""
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"device {name!r} is not a torch device (cpu, cuda, cuda:0, ...)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} asked for, but this machine has no CUDA device; use device:=cpu")
    return device


def views_for_field_of_view(coverage_deg: float) -> int:
    """yaw_views 0's choice for a sensor seeing `coverage_deg` of azimuth (lpr_core.geometry.azimuth_coverage_deg):
    2 (reverse revisits describe alike) for a whole sweep, 1 below NARROW_FOV_DEG, where the scan turned 180 degrees
    faces what the sensor never sees and only adds look-alike matches (README: the Livox Avia's hku_mb)."""
    return 2 if coverage_deg >= NARROW_FOV_DEG else 1


def file_digest(path: str | Path) -> str:
    """sha256 of a file's bytes (first 16 hex digits)."""
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()[:16]


def read_sidecar(path: str | Path) -> dict[str, Any]:
    """The JSON sidecar of a checkpoint file (<file>.json)."""
    path = Path(path)
    sidecar_path = path.with_name(path.name + ".json")
    try:
        sidecar = json.loads(sidecar_path.read_text())
    except FileNotFoundError as exc:
        raise ConfigError(f"checkpoint {path} has no sidecar {sidecar_path} (model, parameters, preprocessing)") from exc
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"checkpoint sidecar {sidecar_path} is unreadable: {exc}") from exc
    if not isinstance(sidecar, dict):
        raise ConfigError(f"checkpoint sidecar {sidecar_path} is not a JSON object")
    return sidecar


class TorchDescriptorModel(DescriptorModel):
    """A DescriptorModel whose descriptor is a torch network's output (also its search key; L2 distance).

    Subclasses give build_network(), descriptor_dim and, where their inputs are more than `points`, to_tensors().
    Their Params carry `input_points`, the point count the network was built for. With yaw_views V > 1 (set by
    load_model from the detector config), a descriptor is the sum of the network's descriptors of the scan turned
    about the sensor by k * 360 / V degrees, rescaled to their mean norm: V = 2 makes a street driven the other way
    give the same descriptor, whatever the network learned. V = 0 (AUTO_VIEWS) is chosen by the sensor's field of
    view from the first scan described (views_for_field_of_view), and then kept: set_yaw_views(0) starts over."""

    needs_checkpoint = True
    normalized_input: ClassVar[bool] = True  # the network expects points scaled into [-1, 1] (preprocessing.normalize)

    def __init__(self, params: ModelParams, preprocessing: PreprocessConfig, device: str = "cpu") -> None:
        super().__init__(params, preprocessing, device)
        self.torch_device = torch_device(device)
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(INIT_SEED)
            network = self.build_network()
        self.network = network.to(self.torch_device).eval()
        self.weights: str | None = None  # the loaded checkpoint's path, UNTRAINED, or None before either
        self._weights_digest = ""
        self.sidecar_info: dict[str, Any] = {}
        self.yaw_views = 1
        self.yaw_views_setting = 1  # what the config asked for (AUTO_VIEWS: yaw_views is chosen per sensor)

    @abstractmethod
    def build_network(self) -> torch.nn.Module:
        """The untrained network for self.params."""

    @property
    @abstractmethod
    def descriptor_dim(self) -> int:
        """Length of the descriptor."""

    @classmethod
    def check_preprocessing(cls, params: ModelParams, p: PreprocessConfig) -> None:
        super().check_preprocessing(params, p)
        if p.normalize != cls.normalized_input:
            raise ConfigError(f"model {cls.name} takes {'normalised' if cls.normalized_input else 'metric'} points: "
                              f"set preprocessing.normalize: {str(cls.normalized_input).lower()}")

    def network_scan(self, scan: PreparedScan) -> PreparedScan:
        """The scan as the network takes it, before any turn (views_of turns this): the scan itself here; a model
        whose network reads its points in an order of its own gives them that order (a turn about the vertical
        axis keeps distances, so the turned copies keep it and it is computed once per scan)."""
        return scan

    def to_tensors(self, batch: Sequence[PreparedScan]) -> dict[str, torch.Tensor]:
        """Network inputs of scans from views_of (CPU tensors); the default is `points`: B x N x 3 (equal sizes)."""
        return {"points": torch.from_numpy(np.stack([s.points for s in batch]).astype(np.float32))}

    def embed(self, inputs: dict[str, torch.Tensor]) -> torch.Tensor:
        """The network on to_tensors() output (moved to the model's device): B x descriptor_dim."""
        return self.network(**{k: v.to(self.torch_device) for k, v in inputs.items()})

    def set_yaw_views(self, views: int) -> None:
        """Describe with `views` turned copies of each scan from now on (0: chosen at the next scan described)."""
        self.yaw_views = 1 if views == AUTO_VIEWS and self.needs_camera else views  # a camera model never turns
        self.yaw_views_setting = self.yaw_views

    def choose_yaw_views(self, views: int) -> None:
        """yaw_views 0 (auto) chose `views`: describe with it until set_yaw_views (the setting stays 0)."""
        self.yaw_views = views

    @contextmanager
    def trying_yaw_views(self, views: int) -> Iterator[None]:
        """Inside the block the model is as with `views` (its schema, its calibrated threshold); the count in use
        before it comes back after, whatever the block raised."""
        before = self.yaw_views
        self.yaw_views = views
        try:
            yield
        finally:
            self.yaw_views = before

    def settle_yaw_views(self, sensor_points: np.ndarray) -> int:
        """With yaw_views 0 (auto) still to choose, choose the count for the sensor that saw these points (sensor
        frame, metres) and keep it; returns the count in use."""
        if self.yaw_views == AUTO_VIEWS:
            self.choose_yaw_views(views_for_field_of_view(azimuth_coverage_deg(sensor_points)))
        return self.yaw_views

    def views_of(self, batch: Sequence[PreparedScan]) -> list[PreparedScan]:
        """What the network takes for the descriptors of `batch` (each scan through network_scan): with yaw_views V,
        each scan turned by k * 360 / V degrees about the sensor, view by view (V x B scans); B scans when V is 1."""
        if self.yaw_views == AUTO_VIEWS and batch:
            self.settle_yaw_views(batch[0].sensor_points())
        views = self.yaw_views
        scans = [self.network_scan(s) for s in batch]
        if views <= 1:
            return scans
        return [turned_about_sensor(p, 2 * np.pi * k / views) if k else p for k in range(views) for p in scans]

    def embed_views(self, batch: Sequence[PreparedScan]) -> torch.Tensor:
        """B x descriptor_dim descriptors of prepared scans: the network's, or its yaw_views sum (class docstring)."""
        if self.yaw_views == AUTO_VIEWS and batch:
            self.settle_yaw_views(batch[0].sensor_points())
        if self.yaw_views <= 1:
            return self.embed(self.to_tensors(self.views_of(batch)))
        out = self.embed(self.to_tensors(self.views_of(batch))).reshape(self.yaw_views, len(batch), -1)
        total = out.sum(dim=0)
        mean_norm = out.norm(dim=2).mean(dim=0, keepdim=True).T
        return total * (mean_norm / total.norm(dim=1, keepdim=True).clamp_min(1e-12))

    @property
    def descriptor_shape(self) -> tuple[int, ...]:
        return (self.descriptor_dim,)

    @property
    def key_dim(self) -> int:
        return self.descriptor_dim

    @property
    def parameter_count(self) -> int:
        return sum(p.numel() for p in self.network.parameters())

    def describe(self, batch: Sequence[PreparedScan]) -> np.ndarray:
        if self.weights is None:
            raise ConfigError(f"model {self.name} has no weights loaded (set the checkpoint parameter, or "
                              f"checkpoint: {UNTRAINED} for untrained weights)")
        with torch.inference_mode():
            out = self.embed_views(batch)
        return out.float().cpu().numpy().reshape(len(batch), self.descriptor_dim)

    def key(self, descriptors: np.ndarray) -> np.ndarray:
        return descriptors.reshape(len(descriptors), -1).astype(np.float32)

    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, None]:
        return l2_distance(query, candidates)

    def weights_digest(self) -> str:
        return self._weights_digest

    def use_untrained_weights(self) -> None:
        """Describe with the seeded initial weights (for shapes, timings and tests)."""
        self.weights = UNTRAINED
        self._weights_digest = f"untrained-seed{INIT_SEED}"
        self.sidecar_info = {}

    def sidecar(self, info: dict[str, Any] | None = None) -> dict[str, Any]:
        """What the checkpoint's JSON sidecar records: identity, then `info` (training command, data, metrics...).
        Values are as JSON gives them back (tuples as lists), so a loaded sidecar compares equal."""
        identity = {"model": self.name, "params": asdict(self.params), "preprocessing": asdict(self.preprocessing),
                    "preprocessing_hash": self.preprocessing.digest()}
        return {**json.loads(json.dumps(identity)), **(info or {})}

    def save_checkpoint(self, path: str | Path, info: dict[str, Any] | None = None) -> None:
        """Write the state dict and its JSON sidecar, each atomically (temporary file, then rename). The sidecar
        records this model's yaw_views: a `distance_threshold` in `info` is one for descriptors of that many views."""
        path = Path(path)
        if self.yaw_views == AUTO_VIEWS and "distance_threshold" in (info or {}):
            raise ValueError("a distance_threshold is one for a yaw_views count: yaw_views 0 has not chosen one yet")
        info = {"yaw_views": self.yaw_views, **(info or {})}
        with atomic_write(path) as f:
            torch.save(self.network.state_dict(), f)
        atomic_write_text(path.with_name(path.name + ".json"), json.dumps(self.sidecar(info), indent=1))
        self.weights, self._weights_digest, self.sidecar_info = str(path), file_digest(path), dict(info or {})

    def load_checkpoint(self, path: str | Path) -> None:
        path = Path(path)
        sidecar = read_sidecar(path)
        mine = self.sidecar()
        for field, what in (("model", "model"), ("params", "parameters"), ("preprocessing_hash", "preprocessing")):
            if sidecar.get(field) != mine[field]:
                raise ConfigError(f"checkpoint {path} was trained for {what} {_difference(sidecar.get(field), mine[field])}")
        try:
            state = torch.load(path, map_location=self.torch_device, weights_only=True)
            self.network.load_state_dict(state)
        except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
            raise ConfigError(f"checkpoint {path} is not a state dict of {self.name}: {str(exc).splitlines()[0]}") from exc
        self.network.eval()
        self.weights = str(path)
        self._weights_digest = file_digest(path)
        self.sidecar_info = {k: v for k, v in sidecar.items() if k not in mine}

    def schema_digest(self) -> str:
        base = super().schema_digest()
        if self.yaw_views == 1:
            return base
        return hashlib.sha256(f"{base}:yaw_views={self.yaw_views}".encode()).hexdigest()[:16]

    @property
    def calibrated_threshold(self) -> float | None:
        """The distance_threshold calibrated on validation data for this yaw_views, if the sidecar records one:
        `distance_threshold` is the one of the training's validation (at the sidecar's `yaw_views`, 1 when absent),
        `distance_thresholds` holds those `lpr calibrate` added, by yaw_views."""
        value = (self.sidecar_info.get("distance_thresholds") or {}).get(str(self.yaw_views))
        if value is None and self.yaw_views == int(self.sidecar_info.get("yaw_views", 1)):
            value = self.sidecar_info.get("distance_threshold")
        return float(value) if isinstance(value, (int, float)) and value > 0 else None


def _difference(theirs: Any, mine: Any) -> str:
    """'X; this run uses Y', naming only the differing keys when both are mappings."""
    if isinstance(theirs, dict) and isinstance(mine, dict):
        keys = sorted(k for k in set(theirs) | set(mine) if theirs.get(k) != mine.get(k))
        return "; ".join(f"{k}={theirs.get(k)!r} (this run: {mine.get(k)!r})" for k in keys)
    return f"{theirs!r}; this run uses {mine!r}"
