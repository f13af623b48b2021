"""Model registry: name -> "module:Class", imported only when asked for, so a Scan Context node never imports torch.

    load_model(config)  ->  a DescriptorModel with its preprocessing and weights, as the node, `lpr replay`,
                            `lpr descriptors`, training validation and `lpr eval` all use it
"""

from __future__ import annotations

import importlib
import importlib.util
import sys
from collections.abc import Callable
from typing import TYPE_CHECKING

from lpr_core.errors import ConfigError
from lpr_core.models.base import DescriptorModel, ModelParams
from lpr_core.preprocess import PreprocessConfig

if TYPE_CHECKING:
    from lpr_core.config import DetectorConfig

REGISTRY: dict[str, str] = {
    "scan_context": "lpr_core.models.scan_context:ScanContext",
    "fgf_net": "lpr_core.models.fgf_net:FGFNet",
    "mmdf": "lpr_core.models.mmdf:MMDF",
    "gcp_net": "lpr_core.models.gcp_net:GCPNet",
    "mpoe_net": "lpr_core.models.mpoe_net:MPOENet",
    "ptnet_plt": "lpr_core.models.ptnet_plt:PTNetPLT",
}
UNTRAINED = "none"  # checkpoint value for untrained weights (lpr_core.models.torch_model.UNTRAINED)


def model_class(name: str) -> type[DescriptorModel]:
    """The model class registered under `name` (imported now), or a ConfigError listing what exists."""
    if name not in REGISTRY:
        raise ConfigError(f"unknown model {name!r}; available: {', '.join(REGISTRY)}")
    module_name, _, class_name = REGISTRY[name].partition(":")
    try:
        module = importlib.import_module(module_name)
    except ModuleNotFoundError as exc:
        if exc.name != module_name:
            raise
        raise ConfigError(f"model {name!r} is not implemented yet; available: {', '.join(available())}") from exc
    return getattr(module, class_name)


def available() -> list[str]:
    """Registered models whose module exists (without importing them)."""
    return [n for n, target in REGISTRY.items() if importlib.util.find_spec(target.partition(":")[0]) is not None]


def build_model(name: str, params: dict, preprocessing: PreprocessConfig, device: str = "cpu") -> DescriptorModel:
    """Instantiate a model from its `<name>.*` parameters and its preprocessing (weights not loaded)."""
    cls = model_class(name)
    return cls(cls.Params.from_dict(name, params), preprocessing, device)


def _warn(text: str) -> None:
    print(f"warning: {text}", file=sys.stderr)


def load_model(config: DetectorConfig, warn: Callable[[str], None] = _warn) -> DescriptorModel:
    """The model of `config` with its preprocessing and weights: `checkpoint: ""` takes the shipped checkpoint,
    `none` untrained weights (with a warning), anything else a checkpoint file. Caps torch's threads at
    config.num_threads so the model never starves the SLAM it serves."""
    model = build_model(config.model, config.model_params, config.preprocessing, config.device)
    if not model.needs_checkpoint:
        if config.checkpoint not in ("", UNTRAINED):
            model.load_checkpoint(config.checkpoint)  # refuses with a message
        return model
    import torch

    torch.set_num_threads(config.num_threads)
    model.set_yaw_views(config.yaw_views)  # type: ignore[attr-defined]
    checkpoint = resolve_checkpoint(config.model, config.checkpoint)
    if checkpoint is None:
        warn(f"model {config.model} runs with untrained weights (checkpoint: {UNTRAINED}): descriptors are random "
             "projections, good for shapes and timings, not for loop closure")
        model.use_untrained_weights()  # type: ignore[attr-defined]
    else:
        model.load_checkpoint(checkpoint)
    return model


def resolve_checkpoint(model: str, checkpoint: str) -> str | None:
    """The checkpoint file a learned model loads (None: untrained), or a ConfigError saying how to get one."""
    from lpr_core.resources import shipped_checkpoint

    if checkpoint == UNTRAINED:
        return None
    if checkpoint:
        return checkpoint
    shipped = shipped_checkpoint(model)
    if shipped is None:
        raise ConfigError(f"model {model} has no shipped checkpoint in this install: train one with "
                          f"`lpr train --model {model} --data sim:0 --out DIR` and set checkpoint:=DIR/{model}.pt, "
                          f"or set checkpoint:={UNTRAINED} for untrained weights")
    return str(shipped)


__all__ = ["REGISTRY", "DescriptorModel", "ModelParams", "available", "build_model", "load_model", "model_class"]
