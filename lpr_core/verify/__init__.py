"""Geometric verification of loop candidates: downsampled keyframe clouds, deskewing, ICP with a covariance."""

from lpr_core.verify.covariance import covariance_in_match_frame, to_ros_order, to_rotation_first
from lpr_core.verify.deskew import deskew, relative_motion_poses
from lpr_core.verify.icp import Verification, VerificationConfig, VerificationError, downsample_cloud, verify_candidate

__all__ = [
    "Verification",
    "VerificationConfig",
    "VerificationError",
    "covariance_in_match_frame",
    "deskew",
    "downsample_cloud",
    "relative_motion_poses",
    "to_ros_order",
    "to_rotation_first",
    "verify_candidate",
]
