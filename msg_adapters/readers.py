"""Moved to lpr_core.io.readers (datasets read files without the message room); kept for old imports."""

from lpr_core.io.readers import *  # noqa: F403
from lpr_core.io.readers import read_kitti_bin, read_kitti_calib, read_kitti_poses, read_scan_file  # noqa: F401
