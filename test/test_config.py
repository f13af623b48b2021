"""Parameters: config/<model>.yaml defaults, params-file and override precedence, validation messages."""

from __future__ import annotations

from pathlib import Path

import pytest

from lpr_core.config import DetectorConfig, load_detector_config, model_defaults, read_params_file
from lpr_core.errors import ConfigError

REPO = Path(__file__).resolve().parents[1]


def test_model_defaults_come_from_the_models_params_file():
    params = model_defaults("scan_context")
    assert params["model"] == "scan_context"
    assert params["distance_threshold"] == pytest.approx(0.13)
    assert params["preprocessing.max_range_m"] == pytest.approx(80.0)
    assert params["scan_context.num_rings"] == 20


def test_params_file_and_overrides_take_precedence_in_order(tmp_path):
    params_file = tmp_path / "mine.yaml"
    params_file.write_text("loop_closure_node:\n  ros__parameters:\n    exclusion_window_s: 15.0\n"
                           "    distance_threshold: 0.2\n    preprocessing:\n      max_range_m: 60.0\n")
    config = load_detector_config(params_file, overrides=["distance_threshold=0.1", "scan_context.num_sectors=120"])
    assert config.exclusion_window_s == 15.0
    assert config.distance_threshold == 0.1
    assert config.preprocessing.max_range_m == 60.0
    assert config.model_params["num_sectors"] == 120
    assert config.top_k == 3  # untouched: the model's default


def test_the_shipped_params_file_loads_as_the_node_would(tmp_path):
    config = DetectorConfig.from_params(read_params_file(REPO / "config" / "scan_context.yaml"))
    assert config.model == "scan_context" and config.exclusion_window_s == 30.0


def test_integral_numbers_are_accepted_where_the_type_allows():
    config = load_detector_config(overrides={"exclusion_window_s": 15, "top_k": 3.0, "scan_context.num_rings": 40})
    assert config.exclusion_window_s == 15.0 and isinstance(config.exclusion_window_s, float)
    assert config.top_k == 3 and isinstance(config.top_k, int)
    assert config.model_params["num_rings"] == 40


def test_node_only_parameters_are_accepted_by_replay():
    config = load_detector_config(overrides={"queue_size": 3, "diagnostics_period_s": 2.0})
    assert config.model == "scan_context"


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        ({"model": "no_such_model"}, "unknown model 'no_such_model'"),
        ({"distance_threshold": 0.0}, "distance_threshold must be positive"),
        ({"distance_threshold": -1}, "distance_threshold must be positive"),
        ({"checkpoint": "/nonexistent/weights.pt"}, "checkpoint '/nonexistent/weights.pt' does not exist"),
        ({"exclusion_window": 15}, "unknown parameter 'exclusion_window'"),
        ({"preprocessing.voxel": 0.2}, "unknown preprocessing parameter"),
        ({"top_k": "many"}, "parameter top_k"),
        ({"top_k": 1.5}, "parameter top_k must be an integer"),
        ({"scan_context.num_rings": 20.5}, "parameter scan_context.num_rings must be an integer"),
        ({"preprocessing.num_points": 4096.7}, "parameter preprocessing.num_points must be an integer"),
        ({"preprocessing.normalize": "yes"}, "must be true or false"),
        ({"preprocessing.sampling": "every_other"}, "must be one of"),
        ({"preprocessing.normalize": True}, "normalised points would all fall in ring 0"),
        ({"camera_extrinsic": [1.0, 2.0]}, "takes 6 numbers"),
    ],
)
def test_bad_parameters_are_refused_with_a_message_naming_them(overrides, message):
    with pytest.raises(ConfigError, match=message.replace("(", r"\(").replace(")", r"\)")):
        load_detector_config(overrides=overrides)


def test_a_params_file_without_ros__parameters_is_refused(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("model: scan_context\n")
    with pytest.raises(ConfigError, match="ros__parameters"):
        read_params_file(bad)


NODE_POLICY = ("keyframe_every_n", "keyframe_distance_m", "keyframe_rotation_deg", "exclusion_window_s", "top_k",
               "verification", "max_loop_rate_hz", "odometry_drift", "odometry_slack_m", "loop_consistency", "min_points")


def test_every_models_config_keeps_the_same_node_policy_so_models_differ_only_in_descriptors():
    """Keyframes, exclusion window, candidates, verification and the drift check do not depend on the descriptor:
    a learned model's config once made every scan a keyframe (0 m / 0 deg) where Scan Context's keyframes are 1 m /
    10 deg apart, so the same drive gave its database 2.6x the keyframes."""
    reference = load_detector_config(REPO / "config" / "scan_context.yaml")
    files = sorted((REPO / "config").glob("*.yaml"))
    assert len(files) >= 6
    for path in files:
        config = load_detector_config(path)
        differing = {name: getattr(config, name) for name in NODE_POLICY if getattr(config, name) != getattr(reference, name)}
        assert not differing, f"{path.name}: {differing} (scan_context.yaml: {[getattr(reference, n) for n in differing]})"
        assert config.verification_config() == reference.verification_config(), path.name  # the ICP acceptance
    assert reference.keyframe_distance_m == 1.0 and reference.keyframe_rotation_deg == 10.0 and reference.top_k == 3
