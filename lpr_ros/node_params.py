"""The node's parameters as ROS 2 users expect them: typed, described, ranged, read-only where they fix the database.

Every parameter the detector reads is declared, with its default from config/<model>.yaml (else the dataclass
default): DetectorConfig's fields, `preprocessing.*` (PreprocessConfig), `icp.*` (VerificationConfig), the model's
own `<model>.*` (its Params), and the node's own settings (queue, diagnostics). Descriptions come from the comments
beside the dataclass fields, so they are written once.

Declaring. rclpy 7.1.6 refuses an int for a parameter declared as a double, so `-p exclusion_window_s:=15` would
stop the node. The node is created with `automatically_declare_parameters_from_overrides=True`; each override so
declared is read, undeclared, coerced by lpr_core.typed (the rules `lpr replay --params` follows) and declared again
with its descriptor (`ignore_override=True`). An override the node does not know is named in a warning.

Changing. `ros2 param set` on a read-only parameter is refused by rclpy; an int for a double is made a double
first (a pre-set callback); every other change is validated as at start (DetectorConfig.from_params and the node's
own checks) and refused with the reason, or applied between two scans.
"""

from __future__ import annotations

import dataclasses
import inspect
import re
from dataclasses import dataclass
from functools import cache
from typing import Any, Literal, get_args, get_origin

from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.node import Node
from rclpy.parameter import Parameter

from lpr_core.config import NODE_PARAMS, DetectorConfig, model_defaults
from lpr_core.errors import ConfigError
from lpr_core.typed import coerce, field_types

USE_SIM_TIME = "use_sim_time"
# The node's diagnostics settings (diagnostic_updater's conventions), part of lpr_core.config.NODE_PARAMS (`lpr replay`
# skips them).
DIAGNOSTIC_PARAMS: dict[str, Any] = {name: value for name, value in NODE_PARAMS.items() if name.startswith("diagnostics.")}
NODE_ONLY: dict[str, Any] = {**NODE_PARAMS, **DIAGNOSTIC_PARAMS}
NODE_TYPES: dict[str, Any] = {"queue_size": int, "diagnostics_period_s": float, "sync_wait_s": float, "map_frame": str,
                              "markers_max_edges": int,
                              **{name: float for name in DIAGNOSTIC_PARAMS}}
NODE_DESCRIPTIONS = {
    "queue_size": "scans waiting for the worker; beyond it the oldest are dropped (counted in /diagnostics)",
    "diagnostics_period_s": "/diagnostics period",
    "sync_wait_s": "wait up to this long (wall time) for the odometry (and image) stamped after a scan",
    "map_frame": "frame of the stored poses, for ~/relocalization into an earlier session",
    "markers_max_edges": "~/markers shows the newest this many loop edges (memory stays bounded)",
    "diagnostics.window_s": "/diagnostics counts problems and measures rates and latency over the last this many seconds",
    "diagnostics.stale_timeout_s": "/diagnostics is STALE when no scan arrived for this long",
    "diagnostics.min_rate_hz": "points frequency check: WARN below this rate (0: no lower bound)",
    "diagnostics.max_rate_hz": "points frequency check: WARN above this rate (0: no upper bound)",
    "diagnostics.rate_tolerance": "points frequency check: the bounds are widened by this fraction",
}

# Descriptions where the comment beside a dataclass field is missing or says too little.
DESCRIPTIONS = {
    "distance_threshold": "a candidate is a loop when its descriptor distance is under this (learned models: 0 = the "
                          "threshold calibrated into the checkpoint)",
    "model": "descriptor model (lpr models lists them); its defaults come from config/<model>.yaml",
    "loop_consistency": "without odometry, N > 0: a verified loop is published only when one of the N keyframes before "
                        "it also had one, to a match within N keyframes of it (0: off)",
    "device": "torch device of a learned model: cpu, cuda, cuda:0, ...",
    "yaw_views": "learned models: the descriptor is summed over the scan turned by k x 360 / yaw_views degrees (2: "
                 "reverse revisits describe alike); 0: chosen at the first keyframe, 2 for a sensor seeing at least 180 "
                 "degrees of azimuth, else 1 (1 may still become 2 within 10 keyframes, after a part sweep; a saved "
                 "database keeps the count its keyframes were described with)",
    "preprocessing.min_range_m": "drop points closer than this to the sensor",
    "preprocessing.max_range_m": "drop points farther than this (Scan Context: also its radius)",
    "preprocessing.ground_removal": "none, ransac (fit a plane) or band (drop points near the sensor's ground height)",
    "preprocessing.voxel_size_m": "voxel downsampling before the model (0: off)",
    "preprocessing.sampling": "none, random or fps: how num_points points are picked",
    "preprocessing.seed": "random seed of sampling and RANSAC (the same scan gives the same descriptor)",
    "scan_context.num_rings": "radial bins of the Scan Context image (the ring key's length)",
    "scan_context.num_sectors": "angular bins of the Scan Context image (yaw resolution 360 / num_sectors deg)",
}

# What fixes the keyframe database (or the node's wiring): declared read_only, set at start only.
FIXES_DATABASE = ("model", "checkpoint", "device", "yaw_views", "database_path", "database_index", "verification",
                  "icp.voxel_size_m")
RESTART_ONLY = ("num_threads", "camera_slop_s", "camera_extrinsic", "lidar_extrinsic")
# Ranges where there is one (inclusive). validate() still checks what depends on other values.
RANGES: dict[str, tuple[float, float]] = {
    "distance_threshold": (0.0, 100.0),
    "candidate_threshold": (0.0, 100.0),
    "odometry_drift": (0.0, 1.0),
    "odometry_slack_m": (0.0, 1000.0),
    "loop_consistency": (0, 100),
    "exclusion_window_s": (0.0, 86400.0),
    "top_k": (1, 100),
    "yaw_views": (0, 8),
    "keyframe_every_n": (1, 1000),
    "keyframe_distance_m": (0.0, 1000.0),
    "keyframe_rotation_deg": (0.0, 360.0),
    "min_points": (0, 10_000_000),
    "novelty_threshold": (0.0, 100.0),
    "max_loop_rate_hz": (0.0, 1000.0),
    "autosave_period_s": (0.0, 86400.0),
    "num_threads": (1, 1024),
    "camera_slop_s": (0.0, 10.0),
    "queue_size": (1, 1000),
    "markers_max_edges": (0, 1_000_000),
    "diagnostics_period_s": (0.01, 3600.0),
    "sync_wait_s": (0.0, 10.0),
    "diagnostics.window_s": (0.1, 3600.0),
    "diagnostics.stale_timeout_s": (0.1, 3600.0),
    "diagnostics.min_rate_hz": (0.0, 10000.0),
    "diagnostics.max_rate_hz": (0.0, 10000.0),
    "diagnostics.rate_tolerance": (0.0, 1.0),
    "icp.min_fitness": (0.0, 1.0),
    "icp.min_structure_fitness": (0.0, 1.0),
    "icp.structure_max_normal_z": (0.0, 1.0),
    "icp.ransac_confidence": (0.0, 1.0),
    "icp.ransac_edge_ratio": (0.0, 1.0),
}
_ARRAY_TYPES = {bool: Parameter.Type.BOOL_ARRAY, int: Parameter.Type.INTEGER_ARRAY, float: Parameter.Type.DOUBLE_ARRAY,
                str: Parameter.Type.STRING_ARRAY}
_SCALAR_TYPES = {bool: Parameter.Type.BOOL, int: Parameter.Type.INTEGER, float: Parameter.Type.DOUBLE,
                 str: Parameter.Type.STRING}


@dataclass(frozen=True)
class ParamSpec:
    """One declared parameter: its default, the Python type values are coerced to, and its descriptor's facts."""

    name: str
    default: Any
    annotation: Any
    description: str = ""
    read_only: bool = False
    range: tuple[float, float] | None = None

    @property
    def ros_type(self) -> Parameter.Type | None:
        """The parameter's static ROS type (None: dynamically typed)."""
        return ros_type(self.annotation)

    def coerce(self, value: Any) -> Any:
        """value as this parameter's type (an int for a float, a list of ints for a list of floats), or ConfigError."""
        if self.annotation is Any:
            return value
        if isinstance(value, (list, tuple)) or hasattr(value, "tolist"):
            value = list(value.tolist() if hasattr(value, "tolist") else value)
        typed = coerce(value, self.annotation, self.name)
        return list(typed) if isinstance(typed, tuple) else typed

    def check_range(self, value: Any) -> None:
        if self.range is None or isinstance(value, bool) or not isinstance(value, (int, float)):
            return
        low, high = self.range
        if not low <= value <= high:
            raise ConfigError(f"parameter {self.name} must be within [{low:g}, {high:g}], not {value!r}")

    def descriptor(self, value: Any) -> ParameterDescriptor:
        """The ParameterDescriptor `ros2 param describe` shows; an empty list can only be declared dynamically typed."""
        static = self.ros_type
        text = self.description
        if self.read_only:
            why = "it fixes the keyframe database" if _fixes_database(self.name) else "restart the node to change it"
            text = f"{text} (read-only: {why})" if text else f"read-only: {why}"
        d = ParameterDescriptor(description=text, read_only=self.read_only)
        if static is None or (isinstance(value, list) and not value):
            d.dynamic_typing = True
        if get_origin(self.annotation) is Literal:
            d.additional_constraints = "one of " + ", ".join(str(c) for c in get_args(self.annotation))
        if self.range is not None and static == Parameter.Type.DOUBLE:
            d.floating_point_range = [FloatingPointRange(from_value=float(self.range[0]), to_value=float(self.range[1]))]
        elif self.range is not None and static == Parameter.Type.INTEGER:
            d.integer_range = [IntegerRange(from_value=int(self.range[0]), to_value=int(self.range[1]), step=1)]
        return d


def ros_type(annotation: Any) -> Parameter.Type | None:
    """The ROS parameter type of a dataclass field's annotation, None where it has none (declared dynamically)."""
    origin = get_origin(annotation)
    if annotation in _SCALAR_TYPES:
        return _SCALAR_TYPES[annotation]
    if origin is Literal:
        kinds = {type(c) for c in get_args(annotation)}
        return _SCALAR_TYPES.get(kinds.pop()) if len(kinds) == 1 else None
    if origin in (tuple, list):
        args = [a for a in get_args(annotation) if a is not Ellipsis]
        return _ARRAY_TYPES.get(args[0]) if len(args) == 1 else None
    return None


def _fixes_database(name: str) -> bool:
    return name in FIXES_DATABASE or name.startswith("preprocessing.") or (
        "." in name and name.partition(".")[0] not in ("icp", "diagnostics"))


@cache
def field_comments(cls: type) -> dict[str, str]:
    """The comment beside each field of a dataclass's source (`name: type = default  # comment`)."""
    try:
        source = inspect.getsource(cls)
    except (OSError, TypeError):
        return {}
    comments = {}
    for match in re.finditer(r"^\s{4}(\w+)\s*:[^#\n]*#\s*(.+)$", source, flags=re.MULTILINE):
        comments.setdefault(match.group(1), match.group(2).strip())
    return comments


def _field_default(f: dataclasses.Field) -> Any:
    if f.default is not dataclasses.MISSING:
        return f.default
    if f.default_factory is not dataclasses.MISSING:
        return f.default_factory()
    return None


def _family(cls: type, prefix: str, defaults: dict[str, Any], read_only: bool | None) -> dict[str, ParamSpec]:
    """A spec per field of dataclass cls, named prefix + field, defaults from `defaults` (the yaml) first."""
    types = field_types(cls)
    comments = field_comments(cls)
    specs = {}
    for f in dataclasses.fields(cls):
        name = f"{prefix}{f.name}"
        fixed = read_only if read_only is not None else (name in FIXES_DATABASE or name in RESTART_ONLY)
        default = defaults.get(name, _field_default(f))
        if isinstance(default, tuple):
            default = list(default)
        text = DESCRIPTIONS.get(name) or comments.get(f.name, "")
        specs[name] = ParamSpec(name, default, types[f.name], text, fixed, RANGES.get(name))
    return specs


def parameter_specs(model: str) -> dict[str, ParamSpec]:
    """Every parameter the node declares when it runs `model` (ConfigError for a model without a params file)."""
    from lpr_core.config import NESTED
    from lpr_core.models import model_class
    from lpr_core.preprocess import PreprocessConfig
    from lpr_core.verify import VerificationConfig

    defaults = model_defaults(model)
    params_class = model_class(model).Params
    specs: dict[str, ParamSpec] = {}
    top = {name: kind for name, kind in field_types(DetectorConfig).items() if name not in NESTED}
    comments = field_comments(DetectorConfig)
    for f in dataclasses.fields(DetectorConfig):
        if f.name in top:
            default = defaults.get(f.name, _field_default(f))
            specs[f.name] = ParamSpec(f.name, list(default) if isinstance(default, tuple) else default, top[f.name],
                                      DESCRIPTIONS.get(f.name) or comments.get(f.name, ""),
                                      f.name in FIXES_DATABASE or f.name in RESTART_ONLY, RANGES.get(f.name))
    specs["model"] = dataclasses.replace(specs["model"], default=model)
    specs.update(_family(PreprocessConfig, "preprocessing.", defaults, read_only=True))
    specs.update(_family(VerificationConfig, "icp.", defaults, read_only=None))
    if dataclasses.is_dataclass(params_class):
        specs.update(_family(params_class, f"{model}.", defaults, read_only=True))
    for name, default in NODE_ONLY.items():
        specs[name] = ParamSpec(name, defaults.get(name, default), NODE_TYPES.get(name, Any), NODE_DESCRIPTIONS.get(name, ""),
                                False, RANGES.get(name))
    for name, value in defaults.items():  # anything else the params file sets: from_params judges it
        if name not in specs:
            specs[name] = ParamSpec(name, value, Any, "", True)
    return specs


def detector_params(values: dict[str, Any]) -> dict[str, Any]:
    """The parameters DetectorConfig.from_params reads: all but the node's own."""
    return {name: value for name, value in values.items() if name not in NODE_ONLY}


@dataclass(frozen=True)
class NodeSettings:
    """The node's own settings (queueing, synchronisation, diagnostics), checked like the detector's."""

    queue_size: int = 5
    diagnostics_period_s: float = 1.0
    sync_wait_s: float = 0.2
    map_frame: str = "map"
    markers_max_edges: int = 500
    window_s: float = 10.0
    stale_timeout_s: float = 3.0
    min_rate_hz: float = 5.0
    max_rate_hz: float = 25.0
    rate_tolerance: float = 0.1

    @classmethod
    def from_values(cls, values: dict[str, Any]) -> NodeSettings:
        try:
            settings = cls(
                queue_size=int(values["queue_size"]), diagnostics_period_s=float(values["diagnostics_period_s"]),
                sync_wait_s=float(values["sync_wait_s"]), map_frame=str(values["map_frame"]),
                markers_max_edges=int(values["markers_max_edges"]),
                window_s=float(values["diagnostics.window_s"]), stale_timeout_s=float(values["diagnostics.stale_timeout_s"]),
                min_rate_hz=float(values["diagnostics.min_rate_hz"]), max_rate_hz=float(values["diagnostics.max_rate_hz"]),
                rate_tolerance=float(values["diagnostics.rate_tolerance"]))
        except (TypeError, ValueError) as exc:
            raise ConfigError(f"queue_size must be an integer, the diagnostics and sync settings numbers: {exc}") from exc
        if settings.queue_size < 1 or settings.diagnostics_period_s <= 0 or settings.sync_wait_s < 0:
            raise ConfigError(f"queue_size must be >= 1, diagnostics_period_s > 0 and sync_wait_s >= 0 "
                              f"(got {settings.queue_size}, {settings.diagnostics_period_s}, {settings.sync_wait_s})")
        if settings.window_s <= 0 or settings.stale_timeout_s <= 0 or settings.min_rate_hz < 0 or settings.max_rate_hz < 0:
            raise ConfigError("diagnostics.window_s and diagnostics.stale_timeout_s must be > 0, the rate bounds >= 0")
        if settings.max_rate_hz and settings.max_rate_hz < settings.min_rate_hz:
            raise ConfigError(f"diagnostics.max_rate_hz ({settings.max_rate_hz}) is below diagnostics.min_rate_hz "
                              f"({settings.min_rate_hz}); 0 switches the upper bound off")
        return settings


@dataclass(frozen=True)
class Checked:
    """A validated set of parameter values: the detector's configuration and the node's settings."""

    values: dict[str, Any]
    config: DetectorConfig
    settings: NodeSettings


def check(specs: dict[str, ParamSpec], values: dict[str, Any]) -> Checked:
    """Validate typed values as the node does at start and on every change (ConfigError naming what is wrong)."""
    config = DetectorConfig.from_params(detector_params(values))
    settings = NodeSettings.from_values(values)
    for name, value in values.items():
        if name in specs:
            specs[name].check_range(value)
    return Checked(values, config, settings)


def _other_model_namespace(name: str, model: str) -> bool:
    from lpr_core.models import REGISTRY

    head, dot, _ = name.partition(".")
    return bool(dot) and head in REGISTRY and head != model


def declare_parameters(node: Node) -> tuple[dict[str, ParamSpec], Checked]:
    """Declare every parameter with its descriptor, taking --ros-args / --params-file overrides (coerced to the
    parameter's type); ConfigError when a value is wrong. The node must have been created with
    `automatically_declare_parameters_from_overrides=True`."""
    overrides: dict[str, Any] = {}
    for name, parameter in node.get_parameters_by_prefix("").items():
        if name == USE_SIM_TIME or node.describe_parameter(name).read_only:
            continue  # rclpy's own (start_type_description_service, use_sim_time) stay as they are
        overrides[name] = parameter.value
        node.undeclare_parameter(name)  # qos_overrides.* too: the subscriptions declare them read-only
    model = overrides.get("model", DetectorConfig.model)
    if not isinstance(model, str):
        raise ConfigError(f"parameter model must be a model name, not {model!r}")
    specs = parameter_specs(model)
    unknown = sorted(n for n in overrides if n not in specs and not n.startswith("qos_overrides.")
                     and not _other_model_namespace(n, model))
    if unknown:
        node.get_logger().warning(f"ignoring unknown parameter(s) {', '.join(unknown)}; known: {', '.join(sorted(specs))}")
    values = {name: spec.coerce(overrides.get(name, spec.default)) for name, spec in specs.items()}
    checked = check(specs, values)
    for name, spec in specs.items():
        node.declare_parameter(name, values[name], spec.descriptor(values[name]), ignore_override=True)
    return specs, checked


def as_declared_type(spec: ParamSpec | None, parameter: Parameter) -> Parameter:
    """An int for a double (or ints for doubles) as the declared type, so `ros2 param set ... 15` works; other
    parameters unchanged."""
    if spec is None:
        return parameter
    wanted = spec.ros_type
    if wanted == Parameter.Type.DOUBLE and parameter.type_ == Parameter.Type.INTEGER:
        return Parameter(parameter.name, Parameter.Type.DOUBLE, float(parameter.value))
    if wanted == Parameter.Type.DOUBLE_ARRAY and parameter.type_ == Parameter.Type.INTEGER_ARRAY:
        return Parameter(parameter.name, Parameter.Type.DOUBLE_ARRAY, [float(v) for v in parameter.value])
    return parameter
