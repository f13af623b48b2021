"""The DescriptorModel interface every place-recognition model implements.

A model owns its preprocessing (`prepare`: Scan -> PreparedScan), turns a batch of prepared scans into global
descriptors (`describe`), gives the vector the keyframe database indexes (its search key), and compares
descriptors with its own distance:
- Scan Context: a 20 x 60 descriptor, a 20-d ring key in the KD-tree, the column-shift cosine distance (with yaw);
- the learned networks: a D-d descriptor that is also the key, L2 distance, batched torch inference on CPU or CUDA
  from a checkpoint (state dict + JSON sidecar, see lpr_core.models.torch_model);
- camera models (MMDF) set `needs_camera`: their scans carry a CameraFrame (image, K, T_cam_lidar).
Each model checks at construction that its preprocessing is one it can work with (check_preprocessing).
"""

from __future__ import annotations

import hashlib
import json
from abc import ABC, abstractmethod
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from typing import Any, ClassVar, Self

import numpy as np

from lpr_core.errors import ConfigError
from lpr_core.preprocess import PreparedScan, PreprocessConfig, Preprocessor
from lpr_core.scan import Scan
from lpr_core.typed import from_values


@dataclass(frozen=True)
class ModelParams:
    """Base of each model's typed parameters (`<model>.*` in config/<model>.yaml)."""

    @classmethod
    def from_dict(cls, model: str, values: dict[str, Any]) -> Self:
        return from_values(cls, values, model)


class DescriptorModel(ABC):
    """A global place descriptor. Subclasses set `name`, `Params`, and implement describe/key/distance."""

    name: ClassVar[str]
    Params: ClassVar[type[ModelParams]] = ModelParams
    needs_camera: ClassVar[bool] = False
    needs_checkpoint: ClassVar[bool] = False  # learned models cannot describe anything without trained weights

    def __init__(self, params: ModelParams, preprocessing: PreprocessConfig, device: str = "cpu") -> None:
        self.params = params
        self.preprocessing = preprocessing
        self.device = device
        self.check_preprocessing(params, preprocessing)
        self.preprocessor = Preprocessor(preprocessing)

    @classmethod
    def check_preprocessing(cls, params: ModelParams, p: PreprocessConfig) -> None:
        """Raise ConfigError when preprocessing `p` is not one this model can describe (subclasses add checks)."""
        wanted = getattr(params, "input_points", None)
        if wanted is not None and (p.sampling == "none" or p.num_points != wanted):
            raise ConfigError(f"model {cls.name} is built for {wanted} points per scan: set preprocessing.sampling "
                              f"(random or fps) and preprocessing.num_points: {wanted} (got sampling {p.sampling!r}, "
                              f"num_points {p.num_points})")

    def prepare(self, scan: Scan) -> PreparedScan:
        """The scan as this model's input (crop, ground removal, sampling, normalisation)."""
        return self.preprocessor(scan)

    @property
    def input_points(self) -> int | None:
        """The number of points the model takes per scan (None: any); learned models' Params carry it."""
        return getattr(self.params, "input_points", None)

    @property
    @abstractmethod
    def descriptor_shape(self) -> tuple[int, ...]:
        """Shape of one descriptor."""

    @property
    @abstractmethod
    def key_dim(self) -> int:
        """Length of the search key the keyframe database indexes."""

    @property
    def parameter_count(self) -> int:
        """Learned parameters (0 for training-free models)."""
        return 0

    @abstractmethod
    def describe(self, batch: Sequence[PreparedScan]) -> np.ndarray:
        """Descriptors of a batch of prepared scans: B x descriptor_shape, float32."""

    @abstractmethod
    def key(self, descriptors: np.ndarray) -> np.ndarray:
        """Search keys of B descriptors: B x key_dim, float32."""

    @abstractmethod
    def distance(self, query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, np.ndarray | None]:
        """Distance from one descriptor to M candidates (M,), and the yaw (radians, M) that aligns each
        candidate to the query where the model gives one (None otherwise). Smaller is more similar."""

    def shortlist_size(self, top_k: int) -> int:
        """How many key-space nearest neighbours to re-rank with distance() to report top_k candidates."""
        return top_k

    def load_checkpoint(self, path: str) -> None:
        """Load trained weights; training-free models accept none."""
        raise ConfigError(f"model {self.name} is training-free and takes no checkpoint (got {path!r})")

    def weights_digest(self) -> str:
        """What identifies the weights descriptors come from ('' for training-free models)."""
        return ""

    def schema_digest(self) -> str:
        """Hash of everything that changes descriptors (model, parameters, preprocessing, weights): a database
        built under another digest is refused."""
        what = {"model": self.name, "params": asdict(self.params), "pre": self.preprocessing.digest()}
        if self.weights_digest():
            what["weights"] = self.weights_digest()
        blob = json.dumps(what, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]


def l2_distance(query: np.ndarray, candidates: np.ndarray) -> tuple[np.ndarray, None]:
    """Euclidean distance between flattened descriptors (the learned models' distance)."""
    diff = candidates.reshape(len(candidates), -1) - query.reshape(1, -1)
    return np.sqrt(np.einsum("ij,ij->i", diff, diff)).astype(np.float32), None
