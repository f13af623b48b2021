"""The package's error types: each names what was wrong and where, so callers can catch one family."""


class LprError(Exception):
    """Base class of every error lpr_ros raises on purpose."""


class MessageFormatError(LprError):
    """A ROS message (PointCloud2, Image, CameraInfo, ...) that cannot be decoded as it declares itself."""


class FileFormatError(LprError):
    """A data file (KITTI .bin, PCD, NCLT .bin, calibration, poses) that cannot be read."""


class DatabaseError(LprError):
    """A keyframe database file that is corrupt, truncated or of another model or preprocessing."""


class ConfigError(LprError):
    """A parameter or configuration value that is missing, unknown or out of range."""
