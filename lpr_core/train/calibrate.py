"""`lpr calibrate`: a checkpoint's distance_threshold for other yaw_views, calibrated on held-out data.

    thresholds = calibrate(config, checkpoint, [2])   # {2: {"val_recall_at_1": ..., "val_threshold": ...}}

The threshold is the one reaching F1max on the validation sequences (the loop-closure protocol of the training
config, as `lpr train` calibrates `distance_threshold`), for descriptors of each yaw_views. Each goes into the
checkpoint's sidecar under `distance_thresholds` (by yaw_views) with what measured it under `calibration`; the
sidecar is rewritten atomically and its other entries kept. The weights file is not touched, so keyframe
databases built with them stay valid.
"""

from __future__ import annotations

import json
import time
from pathlib import Path
from typing import Any

from lpr_core.config import load_detector_config
from lpr_core.datasets.base import open_datasets
from lpr_core.datasets.cache import PreparedCache, default_cache_root
from lpr_core.errors import ConfigError
from lpr_core.files import atomic_write_text
from lpr_core.models import load_model, resolve_checkpoint
from lpr_core.models.torch_model import AUTO_VIEW_CHOICES, AUTO_VIEWS, TorchDescriptorModel, read_sidecar
from lpr_core.train.config import TrainConfig
from lpr_core.train.trainer import commit, validate


def calibrate(config: TrainConfig, checkpoint: str, yaw_views: list[int], *, params_file: str | None = None,
              command: str = "", cache_root: Path | None = None) -> dict[int, dict[str, float]]:
    """Validate `checkpoint` ("" the shipped one) at each yaw_views on config.validation and record the
    thresholds in its sidecar; returns the validation figures by yaw_views. yaw_views 0 (chosen by the sensor's
    field of view) stands for each count it can choose."""
    yaw_views = sorted({v for asked in yaw_views for v in (AUTO_VIEW_CHOICES if asked == AUTO_VIEWS else (asked,))})
    if any(v < 1 for v in yaw_views):
        raise ConfigError(f"yaw_views to calibrate must be 1 to 8, or 0 for those the field of view may choose (got {yaw_views})")
    source = commit()  # the code that validates: later commits while it runs are not what it ran
    path = resolve_checkpoint(config.model, checkpoint)
    if path is None:
        raise ConfigError("lpr calibrate needs trained weights, not checkpoint none")
    sidecar_path = Path(path + ".json")
    read_sidecar(path)  # refuses a missing or corrupt sidecar before any work
    sequences = open_datasets(list(config.validation), options=config.source_options(validation=True))
    results: dict[int, dict[str, float]] = {}
    for views in yaw_views:
        detector = load_detector_config(params_file, config.model, {"checkpoint": path, "yaw_views": views,
                                                                    "distance_threshold": 1.0,
                                                                    "num_threads": config.num_threads})
        model = load_model(detector, warn=lambda text: None)
        assert isinstance(model, TorchDescriptorModel)
        figures = validate(model, PreparedCache(cache_root or default_cache_root(), model), sequences, config)
        if not figures["val_threshold"] > 0:
            raise ConfigError(f"validation data {list(config.validation)} has no revisit to calibrate on")
        results[views] = figures
    sidecar = read_sidecar(path)  # re-read: keep whatever changed meanwhile
    thresholds: dict[str, Any] = dict(sidecar.get("distance_thresholds") or {})
    records: dict[str, Any] = dict(sidecar.get("calibration") or {})
    for views, figures in results.items():
        thresholds[str(views)] = figures["val_threshold"]
        records[str(views)] = {"command": command, "commit": source, "validation_data": list(config.validation),
                               "metrics": figures, "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime())}
    sidecar["distance_thresholds"], sidecar["calibration"] = thresholds, records
    atomic_write_text(sidecar_path, json.dumps(sidecar, indent=1))
    return results
