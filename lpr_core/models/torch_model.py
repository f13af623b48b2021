"""What the learned models share: batched torch inference on CPU or CUDA, and checkpoints.

A checkpoint is a state dict (`torch.load(..., weights_only=True)`: nothing is unpickled) plus a JSON sidecar
`<file>.json` naming the model, its parameters, its preprocessing, the training data and the metrics. A
checkpoint of another model, other parameters or another preprocessing is refused with a message naming both.
"""

from __future__ import annotations

import json
import pickle
from abc import abstractmethod
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from typing import Any

import numpy as np
import torch

from lpr_core.errors import ConfigError
from lpr_core.files import atomic_write, atomic_write_text
from lpr_core.models.base import DescriptorModel, ModelParams, l2_distance
from lpr_core.preprocess import PreparedScan, PreprocessConfig


def torch_device(name: str) -> torch.device:
    """A torch device from a parameter value, refusing CUDA where there is none."""
    try:
        device = torch.device(name)
    except RuntimeError as exc:
        raise ConfigError(f"device {name!r} is not a torch device (cpu, cuda, cuda:0, ...)") from exc
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {name!r} asked for, but this machine has no CUDA device; use device:=cpu")
    return device


class TorchDescriptorModel(DescriptorModel):
    """A DescriptorModel whose descriptor is a torch network's output (also its search key; L2 distance)."""

    needs_checkpoint = True

    def __init__(self, params: ModelParams, preprocessing: PreprocessConfig, device: str = "cpu") -> None:
        super().__init__(params, preprocessing, device)
        self.torch_device = torch_device(device)
        self.network = self.build_network().to(self.torch_device).eval()
        self.checkpoint: str | None = None

    @abstractmethod
    def build_network(self) -> torch.nn.Module:
        """The untrained network for self.params."""

    def to_tensors(self, batch: Sequence[PreparedScan]) -> dict[str, torch.Tensor]:
        """Network inputs of a batch; the default is `points`: B x N x 3 (scans of equal size)."""
        return {"points": torch.from_numpy(np.stack([s.points for s in batch]))}

    @property
    def descriptor_shape(self) -> tuple[int, ...]:
        return (self.descriptor_dim,)

    @property
    def key_dim(self) -> int:
        return self.descriptor_dim

    @property
    @abstractmethod
    def descriptor_dim(self) -> int:
        """Length of the descriptor."""

    def describe(self, batch: Sequence[PreparedScan]) -> np.ndarray:
        if self.checkpoint is None:
            raise ConfigError(f"model {self.name} has no trained weights loaded (set the checkpoint parameter)")
        inputs = {k: v.to(self.torch_device) for k, v in self.to_tensors(batch).items()}
        with torch.inference_mode():
            out = self.network(**inputs)
        return out.float().cpu().numpy().reshape(len(batch), self.descriptor_dim)

    def key(self, descriptors: np.ndarray) -> np.ndarray:
        return descriptors.reshape(len(descriptors), -1).astype(np.float32)

    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, None]:
        return l2_distance(query, candidates)

    def sidecar(self, training_data: str = "", metrics: dict[str, float] | None = None) -> dict[str, Any]:
        return {"model": self.name, "params": asdict(self.params), "preprocessing": asdict(self.preprocessing),
                "preprocessing_hash": self.preprocessing.digest(), "training_data": training_data, "metrics": metrics or {}}

    def save_checkpoint(self, path: str | Path, training_data: str = "", metrics: dict[str, float] | None = None) -> None:
        """Write the state dict and its JSON sidecar, each atomically (temporary file, then rename)."""
        path = Path(path)
        with atomic_write(path) as f:
            torch.save(self.network.state_dict(), f)
        atomic_write_text(path.with_name(path.name + ".json"), json.dumps(self.sidecar(training_data, metrics), indent=1))
        self.checkpoint = str(path)

    def load_checkpoint(self, path: str | Path) -> None:
        path = Path(path)
        sidecar_path = path.with_name(path.name + ".json")
        try:
            sidecar = json.loads(sidecar_path.read_text())
        except FileNotFoundError as exc:
            raise ConfigError(f"checkpoint {path} has no sidecar {sidecar_path} (model, parameters, preprocessing)") from exc
        except (OSError, json.JSONDecodeError) as exc:
            raise ConfigError(f"checkpoint sidecar {sidecar_path} is unreadable: {exc}") from exc
        mine = self.sidecar()
        for field, what in (("model", "model"), ("params", "parameters"), ("preprocessing_hash", "preprocessing")):
            if sidecar.get(field) != mine[field]:
                raise ConfigError(f"checkpoint {path} was trained for {what} {sidecar.get(field)!r}; "
                                  f"this node runs {mine[field]!r}")
        try:
            state = torch.load(path, map_location=self.torch_device, weights_only=True)
            self.network.load_state_dict(state)
        except (RuntimeError, OSError, EOFError, ValueError, pickle.UnpicklingError) as exc:
            raise ConfigError(f"checkpoint {path} is not a state dict of {self.name}: {str(exc).splitlines()[0]}") from exc
        self.network.eval()
        self.checkpoint = str(path)
