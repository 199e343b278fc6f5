# Copyright 2026 The liteloc_ros Authors
#
# Licensed under the Apache License, Version 2.0 (the "License");
# you may not use this file except in compliance with the License.
# You may obtain a copy of the License at
#
#     http://www.apache.org/licenses/LICENSE-2.0
#
# Unless required by applicable law or agreed to in writing, software
# distributed under the License is distributed on an "AS IS" BASIS,
# WITHOUT WARRANTIES OR CONDITIONS OF ANY KIND, either express or implied.
# See the License for the specific language governing permissions and
# limitations under the License.

"""The liteloc_msgs interface package: generated types, constants and a real DDS round trip."""

import os
from pathlib import Path
import re
import threading
import time

import pytest

REPO = Path(__file__).resolve().parents[1]
MSG_DIR = REPO / 'msg'
# Distinct from the domains other test modules use; offset per pytest-xdist worker.
DOMAIN_ID = 57 + int(os.environ.get('PYTEST_XDIST_WORKER', 'gw0').lstrip('gw') or 0)


def _msg_fields(path: Path):
    """Parse a .msg file into ``(constants {name: value}, fields {name: type})``."""
    constants, fields = {}, {}
    for line in path.read_text().splitlines():
        line = line.split('#', 1)[0].strip()
        if not line:
            continue
        m = re.fullmatch(r'(\S+)\s+(\w+)\s*=\s*(\S+)', line)
        if m:
            constants[m.group(2)] = int(m.group(3))
            continue
        type_, name = line.split()
        fields[name] = type_
    return constants, fields


def test_every_msg_file_is_generated():
    import liteloc_msgs.msg

    names = sorted(p.stem for p in MSG_DIR.glob('*.msg'))
    assert names, 'no .msg files in msg/'
    for name in names:
        assert hasattr(liteloc_msgs.msg, name), f'liteloc_msgs.msg.{name} not generated'


def test_localization_status_matches_its_definition():
    from liteloc_msgs.msg import LocalizationStatus

    constants, fields = _msg_fields(MSG_DIR / 'LocalizationStatus.msg')
    for name, value in constants.items():
        assert getattr(LocalizationStatus, name) == value
    assert list(LocalizationStatus.get_fields_and_field_types()) == list(fields)
    assert LocalizationStatus.OK == 0 and LocalizationStatus.NO_MAP == 4
    assert LocalizationStatus.SOURCE_DENSE == 2 and LocalizationStatus.SOURCE_PRIOR == 3


def test_localization_status_field_types():
    from liteloc_msgs.msg import LocalizationStatus

    # rosidl's names for the .msg primitive types used here
    rosidl_type = {'std_msgs/Header': 'std_msgs/Header', 'uint8': 'uint8', 'uint32': 'uint32',
                   'string': 'string', 'float32': 'float'}
    _, fields = _msg_fields(MSG_DIR / 'LocalizationStatus.msg')
    declared = {name: rosidl_type[type_] for name, type_ in fields.items()}
    assert LocalizationStatus.get_fields_and_field_types() == declared


def _status():
    from liteloc_msgs.msg import LocalizationStatus

    msg = LocalizationStatus()
    msg.header.frame_id = 'camera_optical_frame'
    msg.header.stamp.sec = 12
    msg.header.stamp.nanosec = 345
    msg.status = LocalizationStatus.LOST
    msg.pose_source = LocalizationStatus.SOURCE_SPARSE
    msg.reason = 'only 7 inliers'
    msg.sparse_inliers = 7
    msg.dense_matches = 20000
    msg.condensed_matches = 1024
    msg.time_total = 0.25
    msg.frames_dropped = 3
    return msg


@pytest.mark.ros
def test_localization_status_round_trips_over_dds(monkeypatch):
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    import rclpy
    from rclpy.context import Context
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy

    from liteloc_msgs.msg import LocalizationStatus

    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID)
    executor = SingleThreadedExecutor(context=context)
    thread = None
    try:
        node = rclpy.create_node('test_messages', context=context)
        executor.add_node(node)
        qos = QoSProfile(depth=1, reliability=QoSReliabilityPolicy.RELIABLE,
                         durability=QoSDurabilityPolicy.TRANSIENT_LOCAL)
        received = []
        got = threading.Event()

        def on_status(msg):
            received.append(msg)
            got.set()

        node.create_subscription(LocalizationStatus, 'liteloc/status', on_status, qos)
        pub = node.create_publisher(LocalizationStatus, 'liteloc/status', qos)
        thread = threading.Thread(target=executor.spin, daemon=True)
        thread.start()
        sent = _status()
        deadline = time.monotonic() + 10.0
        while not got.is_set() and time.monotonic() < deadline:
            pub.publish(sent)
            got.wait(0.2)
        assert received, 'no LocalizationStatus received within 10 s'
        assert received[0] == sent
        assert received[0].reason == 'only 7 inliers'
        assert received[0].time_total == pytest.approx(0.25)
    finally:
        executor.shutdown()
        if thread is not None:
            thread.join(timeout=5.0)
        rclpy.try_shutdown(context=context)
