"""Shared fixtures: the real scans in ../shared/data/real, and a DDS domain of each test's own."""

from __future__ import annotations

import itertools
import os
from pathlib import Path

import pytest

from lpr_ros.benchmarks import real_data_dir

REPO_ROOT = Path(__file__).resolve().parents[1]

# Every process that starts rclpy stays on localhost; each test that starts nodes gets its own domain.
os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
_domains = itertools.count()


@pytest.fixture
def real_data() -> Path:
    """../shared/data/real; the test skips when it is absent (a user's clone has no ../shared)."""
    found = real_data_dir()
    if found is None:
        pytest.skip(f"real LiDAR data not found at {REPO_ROOT.parent / 'shared/data/real'} (it lives beside the repository, "
                    "in ../shared; or set LPR_REAL_DATA)")
    return found


@pytest.fixture
def ros_domain(monkeypatch: pytest.MonkeyPatch) -> int:
    """A ROS_DOMAIN_ID for this test (and the processes it starts), distinct from other tests and runs."""
    domain = 10 + (os.getpid() * 7 + next(_domains)) % 90
    monkeypatch.setenv("ROS_DOMAIN_ID", str(domain))
    monkeypatch.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    return domain
