"""TrainConfig: how a model is trained (config/train/<model>.yaml), separate from the node's params file.

The model's architecture and preprocessing come from config/<model>.yaml (the node's), so a trained checkpoint
always matches what the node builds. A training file is a flat YAML mapping of the TrainConfig fields, with
`loss:`, `augment:` and `sim:` (simulator options for `sim:` data specs) as nested mappings.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import yaml

from lpr_core.errors import ConfigError
from lpr_core.resources import config_dir
from lpr_core.train.augment import AugmentConfig
from lpr_core.train.losses import LOSSES, LossConfig
from lpr_core.typed import from_values


@dataclass(frozen=True)
class TrainConfig:
    model: str = "fgf_net"
    data: tuple[str, ...] = ("sim:100", "sim:101", "sim:102", "sim:103")  # training specs (lpr_core.datasets)
    validation: tuple[str, ...] = ("sim:900",)  # held out: never trained on
    positive_m: float = 3.0  # loop-closure protocol: same place within 3-5 m ...
    negative_m: float = 20.0  # ... different beyond 20 m (benchmark protocol: 10 m / 50 m)
    min_positive_gap_s: float = 0.0  # positives at least this far apart in time (0: consecutive scans count)
    max_positive_gap_s: float = 0.0  # pseudo-labelled (odometry) data: positives at most this far apart (0: any)
    batch_size: int = 16
    pairs_per_anchor: int = 1  # positives drawn per anchor into its batch
    one_sequence_batches: bool = False  # each batch from one sequence: negatives are places, not other drives
    epochs: int = 8
    steps_per_epoch: int = 0  # 0: every anchor once per epoch
    lr: float = 1e-3
    weight_decay: float = 1e-4
    seed: int = 0
    time_budget_min: float = 60.0  # stop after this much wall time (the checkpoint of the last full epoch stays)
    patience: int = 0  # stop when this many validated epochs in a row did not beat the best one (0: run all epochs)
    num_threads: int = 2
    validation_window_s: float = 10.0  # loop-closure validation: matches older than this
    validation_tp_m: float = 0.0  # validation: a top-1 within this is a true loop (0: positive_m, as mined)
    validation_fp_m: float = 0.0  # ... and one beyond this a false one (0: negative_m). lpr eval scores 3 m / 20 m
    # (LoGG3D-Net); validating at a positive_m of 4 m cannot see a top-1 3-4 m off, which that protocol counts a miss
    validation_yaw_views: int = 0  # validate each epoch at this many views (0: the node's yaw_views); when it differs,
    # the kept checkpoint is calibrated for the node's count at the end (one validation instead of one an epoch)
    train_yaw_views: int = 1  # embed each training scan as the node does with yaw_views V: the sum of V copies turned
    # by k x 360 / V degrees, so the loss sees the node's descriptor (2: a 180-degree turn changes nothing, and
    # augment.rotation_deg 90 then covers every heading); V times the cost of a step
    multistage_chunk: int = 0  # > 0: embed without grad, then backprop in chunks of this many clouds (MinkLoc3Dv2)
    freeze_batchnorm: bool = False  # train with every BatchNorm in eval mode (its initial statistics): for a network
    # whose batch statistics drown the place signal at batch 16 (MPOE-Net: positives as far apart as negatives)
    training_batchnorm: tuple[str, ...] = ()  # with freeze_batchnorm: BatchNorm modules (network.named_modules()
    # names) that still train on batch statistics (MPOE-Net: "bn", after the FC, centres its collapsed descriptors)
    batchnorm_estimate_batches: int = 0  # > 0: before each validation, the BatchNorm layers that train on batch
    # statistics get statistics estimated afresh on this many training batches (precise BN); 0: their running averages
    # (momentum 0.1 from the initial variance 1: a layer whose inputs vary by 1e-10, as MPOE-Net's FC outputs do, keeps
    # 0.9^steps of that 1 for hundreds of steps, so eval mode squashes what training spread)
    loss: LossConfig = field(default_factory=LossConfig)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    sim: dict[str, Any] = field(default_factory=dict)  # options of sim: specs (scans, camera, randomize, spacing)
    validation_sim: dict[str, Any] = field(default_factory=dict)  # ... overridden for the validation specs
    data_options: dict[str, Any] = field(default_factory=dict)  # other sources' options, by source (e.g. bag: {topic: /points})

    def __post_init__(self) -> None:
        if self.loss.name not in LOSSES:
            raise ConfigError(f"loss.name must be one of {', '.join(LOSSES)}, not {self.loss.name!r}")
        if self.validation_yaw_views < 0:
            raise ConfigError(f"validation_yaw_views must be >= 0 (0: the node's yaw_views), got {self.validation_yaw_views}")
        if self.train_yaw_views < 1:
            raise ConfigError(f"train_yaw_views must be >= 1 (1: the network's own descriptor), got {self.train_yaw_views}")
        if self.patience < 0:
            raise ConfigError(f"patience must be >= 0 (0: no early stop), got {self.patience}")
        if self.batch_size < 2 or self.epochs < 1:
            raise ConfigError(f"batch_size must be >= 2 and epochs >= 1 (got {self.batch_size}, {self.epochs})")
        if not 0 < self.positive_m < self.negative_m:
            raise ConfigError(f"need 0 < positive_m < negative_m (got {self.positive_m}, {self.negative_m})")
        if self.validation_tp_m < 0 or self.validation_fp_m < 0 or not 0 < self.validation_radii[0] < self.validation_radii[1]:
            raise ConfigError(f"need 0 < validation_tp_m < validation_fp_m (0: positive_m, negative_m), got "
                              f"{self.validation_tp_m}, {self.validation_fp_m}")

    @property
    def validation_radii(self) -> tuple[float, float]:
        """Validation's true-loop and false-loop distances (m)."""
        return self.validation_tp_m or self.positive_m, self.validation_fp_m or self.negative_m

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> TrainConfig:
        values = dict(values)
        loss = from_values(LossConfig, values.pop("loss", {}) or {}, "loss")
        augment = AugmentConfig.from_dict(values.pop("augment", {}) or {})
        sim = values.pop("sim", {}) or {}
        validation_sim = values.pop("validation_sim", {}) or {}
        data_options = values.pop("data_options", {}) or {}
        return from_values(cls, values, "train", base=cls(loss=loss, augment=augment, sim=dict(sim),
                                                          validation_sim=dict(validation_sim), data_options=dict(data_options)))

    def source_options(self, validation: bool = False) -> dict[str, dict[str, Any]]:
        """Per-source options for lpr_core.datasets.open_dataset (of the training or the validation specs)."""
        return {**{k: dict(v) for k, v in self.data_options.items()},
                "sim": {**self.sim, **(self.validation_sim if validation else {})}}


def train_config_path(model: str) -> Path:
    return config_dir() / "train" / f"{model}.yaml"


def load_train_config(model: str, path: str | Path | None = None, overrides: dict[str, Any] | None = None) -> TrainConfig:
    """config/train/<model>.yaml (or `path`), then overrides."""
    source = Path(path) if path else train_config_path(model)
    try:
        values = yaml.safe_load(source.read_text()) or {}
    except FileNotFoundError as exc:
        raise ConfigError(f"no training config {source}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"training config {source} is not valid YAML: {exc}") from exc
    if not isinstance(values, dict):
        raise ConfigError(f"training config {source} must be a mapping of TrainConfig fields")
    values = {**values, **(overrides or {})}
    values.setdefault("model", model)
    if values["model"] != model:
        raise ConfigError(f"training config {source} is for model {values['model']!r}, not {model!r}")
    return TrainConfig.from_dict(values)
