"""Model registry: name -> DescriptorModel class. The learned networks join as their issues land."""

from __future__ import annotations

from lpr_core.errors import ConfigError
from lpr_core.models.base import DescriptorModel, ModelParams
from lpr_core.models.scan_context import ScanContext
from lpr_core.preprocess import PreprocessConfig

MODELS: dict[str, type[DescriptorModel]] = {ScanContext.name: ScanContext}
PLANNED = ("fgf_net", "mmdf", "gcp_net", "mpoe_net", "ptnet_plt")  # from ../shared/docs/models.md, not built yet


def model_class(name: str) -> type[DescriptorModel]:
    """The model class registered under `name`, or a ConfigError listing what exists."""
    if name in MODELS:
        return MODELS[name]
    if name in PLANNED:
        raise ConfigError(f"model {name!r} is not implemented yet; available: {', '.join(sorted(MODELS))}")
    raise ConfigError(f"unknown model {name!r}; available: {', '.join(sorted(MODELS))}")


def build_model(name: str, params: dict, preprocessing: PreprocessConfig, device: str = "cpu") -> DescriptorModel:
    """Instantiate a model from its `<name>.*` parameters and its preprocessing."""
    cls = model_class(name)
    return cls(cls.Params.from_dict(name, params), preprocessing, device)


__all__ = ["MODELS", "DescriptorModel", "ModelParams", "build_model", "model_class"]
