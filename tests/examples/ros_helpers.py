"""What the ROS tests share: den3d-ros installed as a robot installs it, and ROS 1's messages.

:func:`ros_venv` is a fresh venv with only den3d-client and den3d-ros (``pip install
clients/python clients/ros``), made once per test session; it has no system site-packages
(the node finds rospy in Debian's dist-packages itself) and pip resolves httpx and numpy
through the machine's ordinary pip configuration. :func:`ros_sensor_msgs` is ROS 1's
``sensor_msgs.msg``, or a skip saying how to install it.
"""

from __future__ import annotations

import sys
from pathlib import Path
from typing import Any

import pytest

from den3d_ros.bridge import SYSTEM_ROS_PYTHON
from tests.clients.light_venv import package_venv

ROOT = Path(__file__).resolve().parents[2]
SOURCES = [ROOT / "clients" / "python", ROOT / "clients" / "ros"]


def ros_venv(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``bin`` folder of the session's den3d-ros venv (``den3d-ros-bridge`` is in it)."""
    return package_venv(tmp_path_factory, "den3d-ros-venv", SOURCES)


def ros_sensor_msgs() -> Any:
    """ROS 1's ``sensor_msgs`` package (its ``msg`` and ``point_cloud2`` loaded); skips the
    test when it is not installed."""
    try:
        import sensor_msgs.msg
        import sensor_msgs.point_cloud2
    except ModuleNotFoundError:
        if SYSTEM_ROS_PYTHON not in sys.path:
            sys.path.append(SYSTEM_ROS_PYTHON)
        try:
            import sensor_msgs.msg
            import sensor_msgs.point_cloud2
        except ModuleNotFoundError:
            pytest.skip(
                "ROS 1's sensor_msgs is not installed (Debian: apt-get install ros-core "
                "python3-rospy python3-sensor-msgs)"
            )
    return sensor_msgs
