"""The detector's typed configuration, read from ROS 2 params-files (config/<model>.yaml).

Parameters are flat dotted names, exactly as the node declares them (`exclusion_window_s`,
`preprocessing.max_range_m`, `scan_context.num_rings`): a params-file's nested mappings flatten to these, and
`--ros-args -p name:=value` or `lpr replay --params FILE` override them. Per-model defaults, the distance
threshold among them, live once: in config/<model>.yaml.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np
import yaml

from lpr_core.errors import ConfigError
from lpr_core.preprocess import PreprocessConfig
from lpr_core.resources import config_dir
from lpr_core.typed import coerce, field_types, from_values

if TYPE_CHECKING:
    from lpr_core.verify import VerificationConfig

# Parameters of the live node only (queueing, diagnostics): `lpr replay` reads the same files and skips them.
NODE_PARAMS: dict[str, Any] = {"queue_size": 5, "diagnostics_period_s": 1.0, "sync_wait_s": 0.2, "map_frame": "map",
                               "markers_max_edges": 500,
                               "diagnostics.window_s": 10.0, "diagnostics.stale_timeout_s": 3.0,
                               "diagnostics.min_rate_hz": 5.0, "diagnostics.max_rate_hz": 25.0,
                               "diagnostics.rate_tolerance": 0.1}
NESTED = ("preprocessing", "icp", "model_params")  # DetectorConfig fields filled from dotted namespaces


@dataclass(frozen=True)
class DetectorConfig:
    """Everything the LoopClosureDetector needs; built from flat parameters by from_params()."""

    model: str = "scan_context"
    checkpoint: str = ""  # learned models: "" the shipped checkpoint, "none" untrained weights, else a file
    device: str = "cpu"
    num_threads: int = 2  # torch threads of a learned model: it must not starve the SLAM it serves
    distance_threshold: float = 0.0  # the model's config file gives it (learned models: 0 = the checkpoint's calibrated one)
    candidate_threshold: float = 0.0  # with verification: candidates up to this distance go to ICP (0: distance_threshold)
    exclusion_window_s: float = 30.0  # match only keyframes older than this, in message stamps
    top_k: int = 1  # at most this many loop candidates per query scan, best first
    keyframe_every_n: int = 1  # without odometry: every n-th scan is a keyframe
    keyframe_distance_m: float = 0.0  # with odometry: a keyframe after this much travel (0: use every_n)
    keyframe_rotation_deg: float = 0.0  # ... or this much rotation (0: off)
    min_points: int = 100  # a scan with fewer valid points after preprocessing is rejected
    database_path: str = ""  # load at start, save atomically on shutdown and every autosave period
    database_index: str = "kdtree"  # kdtree (incremental cKDTree + exact tail) or scan (exact matrix-vector search)
    autosave_period_s: float = 60.0  # 0: save on shutdown only
    camera_slop_s: float = 0.05  # camera models: a scan pairs with the image nearest in stamp within this
    camera_extrinsic: tuple[float, ...] = ()  # camera pose in the LiDAR frame: x y z roll pitch yaw, or a 3x4 Tr_velo_to_cam
    lidar_extrinsic: tuple[float, ...] = ()  # LiDAR pose in the odometry's child frame (x y z roll pitch yaw; () = identity)
    verification: Literal["icp", "none"] = "icp"  # geometric verification of candidates against stored keyframe clouds
    max_loop_rate_hz: float = 1.0  # at most this many accepted loops per second of message time (LIO-SAM takes 1/s; 0: no limit)
    yaw_views: int = 1  # learned models: descriptor summed over the scan turned by k*360/yaw_views deg (2: reverse revisits;
    # 0: 2 for a sensor that sees >= 180 deg of azimuth, else 1, chosen at the first keyframe (1 may become 2 within
    # AUTO_VIEWS_REVIEW_KEYFRAMES more, after a part sweep) or by a saved database)
    novelty_threshold: float = 0.0  # without odometry: a scan this close (descriptor distance) to the last keyframe is not one
    odometry_drift: float = 0.05  # with odometry: a loop may put two keyframes this fraction of the distance driven ...
    odometry_slack_m: float = 5.0  # ... plus this away from where odometry puts them (0 drift: no check)
    loop_consistency: int = 0  # without odometry: a verified loop is published only when one of the N keyframes
    # before it also had a verified loop, to a match within N keyframes of this one (0: off)
    preprocessing: PreprocessConfig = field(default_factory=PreprocessConfig)
    icp: dict[str, Any] = field(default_factory=dict)  # `icp.*`: lpr_core.verify.VerificationConfig fields
    model_params: dict[str, Any] = field(default_factory=dict)

    @classmethod
    def from_params(cls, params: dict[str, Any]) -> DetectorConfig:
        """Validate flat parameters (unknown names are refused, not ignored) into a DetectorConfig."""
        model = params.get("model", cls.model)
        if not isinstance(model, str):
            raise ConfigError(f"parameter model must be a model name, not {model!r}")
        scalars = {name: kind for name, kind in field_types(cls).items() if name not in NESTED}
        values: dict[str, Any] = {}
        pre: dict[str, Any] = {}
        icp: dict[str, Any] = {}
        model_params: dict[str, Any] = {}
        for name, value in params.items():
            head, _, rest = name.partition(".")
            if name in NODE_PARAMS:
                continue
            if name in scalars:
                values[name] = coerce(value, scalars[name], name)
            elif head == "preprocessing" and rest:
                pre[rest] = value
            elif head == "icp" and rest:
                icp[rest] = value
            elif head == model and rest:
                model_params[rest] = value
            elif not rest or head not in _other_model_namespaces(model):
                raise ConfigError(f"unknown parameter {name!r}")
        config = cls(**values, preprocessing=PreprocessConfig.from_dict(pre), icp=icp, model_params=model_params)
        config.validate()
        return config

    def validate(self) -> None:
        from lpr_core.models import UNTRAINED, model_class

        cls = model_class(self.model)
        cls.check_preprocessing(cls.Params.from_dict(self.model, self.model_params), self.preprocessing)
        learned = cls.needs_checkpoint
        if self.candidate_threshold < 0:
            raise ConfigError(f"candidate_threshold must be >= 0 (got {self.candidate_threshold})")
        if self.distance_threshold < 0 or (not learned and self.distance_threshold == 0):
            raise ConfigError(f"distance_threshold must be positive (got {self.distance_threshold}); "
                              f"config/{self.model}.yaml gives the model's default")
        if self.exclusion_window_s < 0:
            raise ConfigError(f"exclusion_window_s must be >= 0 (got {self.exclusion_window_s})")
        if self.top_k < 1 or self.keyframe_every_n < 1:
            raise ConfigError(f"top_k and keyframe_every_n must be >= 1 (got {self.top_k}, {self.keyframe_every_n})")
        if self.keyframe_distance_m < 0 or self.keyframe_rotation_deg < 0 or self.autosave_period_s < 0:
            raise ConfigError("keyframe_distance_m, keyframe_rotation_deg and autosave_period_s must be >= 0")
        if self.database_index not in ("kdtree", "scan"):
            raise ConfigError(f"database_index must be kdtree or scan, not {self.database_index!r}")
        if not 0 <= self.yaw_views <= 8:
            raise ConfigError(f"yaw_views must be 1 to 8, or 0 to choose by the sensor's field of view (got {self.yaw_views})")
        if self.yaw_views > 1 and (not learned or cls.needs_camera):
            why = "it sees only the camera's field of view" if cls.needs_camera else "it is training-free"
            raise ConfigError(f"yaw_views {self.yaw_views} does not apply to model {self.model} ({why}): set yaw_views: 1")
        if self.num_threads < 1:
            raise ConfigError(f"num_threads must be >= 1 (got {self.num_threads})")
        if self.loop_consistency < 0:
            raise ConfigError(f"loop_consistency must be >= 0 (0: off; got {self.loop_consistency})")
        if self.camera_slop_s < 0:
            raise ConfigError(f"camera_slop_s must be >= 0 (got {self.camera_slop_s})")
        if min(self.max_loop_rate_hz, self.novelty_threshold, self.odometry_drift, self.odometry_slack_m) < 0:
            raise ConfigError("max_loop_rate_hz, novelty_threshold, odometry_drift and odometry_slack_m must be >= 0")
        from lpr_core.geometry import parse_extrinsic

        if self.camera_extrinsic:
            parse_extrinsic(self.camera_extrinsic, "camera_extrinsic")
        if cls.needs_camera and not self.camera_extrinsic:
            raise ConfigError(f"model {self.model} needs camera_extrinsic: the camera's pose in the LiDAR frame "
                              "(x y z roll pitch yaw), or the 12 numbers of a 3x4 Tr_velo_to_cam")
        if self.lidar_extrinsic:
            parse_extrinsic(self.lidar_extrinsic, "lidar_extrinsic")
        self.verification_config()
        if self.checkpoint not in ("", UNTRAINED) and not Path(self.checkpoint).is_file():
            raise ConfigError(f"checkpoint {self.checkpoint!r} does not exist")
        if learned:
            from lpr_core.models import resolve_checkpoint

            resolve_checkpoint(self.model, self.checkpoint)  # no shipped checkpoint: says how to get one
        elif self.checkpoint == UNTRAINED:
            raise ConfigError(f"model {self.model} is training-free: leave checkpoint empty")


    def verification_config(self) -> VerificationConfig:
        """The `icp.*` parameters as the verifier's typed configuration (lpr_core.verify imports open3d: lazily)."""
        from lpr_core.verify import VerificationConfig

        return from_values(VerificationConfig, self.icp, "icp")

    def lidar_pose_in_child(self) -> np.ndarray:
        """The LiDAR's pose in the odometry's child frame (identity when lidar_extrinsic is not set)."""
        from lpr_core.geometry import parse_extrinsic

        return parse_extrinsic(self.lidar_extrinsic, "lidar_extrinsic") if self.lidar_extrinsic else np.eye(4)


def _other_model_namespaces(model: str) -> set[str]:
    """Namespaces of models other than the running one: a shared params file may carry them; they are ignored."""
    from lpr_core.models import REGISTRY

    return set(REGISTRY) - {model}


def flatten(mapping: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Nested mappings to dotted names: {'a': {'b': 1}} -> {'a.b': 1}."""
    flat: dict[str, Any] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def read_params_file(path: str | Path) -> dict[str, Any]:
    """The flat parameters of a ROS 2 params-file (`<node or /**>: ros__parameters: ...`), all node entries merged."""
    path = Path(path)
    try:
        document = yaml.safe_load(path.read_text())
    except OSError as exc:
        raise ConfigError(f"cannot read params file {path}: {exc.strerror}") from exc
    except yaml.YAMLError as exc:
        raise ConfigError(f"params file {path} is not valid YAML: {exc}") from exc
    if not isinstance(document, dict):
        raise ConfigError(f"params file {path}: expected '<node>: ros__parameters: ...' mappings")
    params: dict[str, Any] = {}
    for node, entry in document.items():
        if not isinstance(entry, dict) or not isinstance(entry.get("ros__parameters"), dict):
            raise ConfigError(f"params file {path}: entry {node!r} has no 'ros__parameters' mapping")
        params.update(flatten(entry["ros__parameters"]))
    return params


def model_defaults(model: str) -> dict[str, Any]:
    """The flat parameters of config/<model>.yaml: the defaults every run of that model starts from."""
    path = config_dir() / f"{model}.yaml"
    if not path.is_file():
        from lpr_core.models import model_class

        model_class(model)  # an unknown or unbuilt model gets that message
        raise ConfigError(f"model {model!r} has no parameter file {path}")
    return read_params_file(path)


def resolve_params(overrides: dict[str, Any]) -> dict[str, Any]:
    """Model defaults (config/<model>.yaml of the model the overrides name) updated with the overrides."""
    model = str(overrides.get("model", DetectorConfig.model))
    return {**model_defaults(model), **overrides}


def load_detector_config(
    params_file: str | Path | None = None, model: str | None = None, overrides: list[str] | dict[str, Any] | None = None
) -> DetectorConfig:
    """The configuration `lpr` commands run with: config/<model>.yaml, then a params-file, then `--model`, then
    NAME=VALUE overrides (values parsed as YAML scalars, as `--ros-args -p` does)."""
    params: dict[str, Any] = read_params_file(params_file) if params_file else {}
    if model:
        params["model"] = model
    if isinstance(overrides, dict):
        params.update(overrides)
    else:
        for item in overrides or []:
            name, sep, value = item.partition("=")
            if not sep or not name:
                raise ConfigError(f"override {item!r} is not NAME=VALUE")
            params[name.strip()] = yaml.safe_load(value)
    return DetectorConfig.from_params(resolve_params(params))
