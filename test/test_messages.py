# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The interface packages: liteloc_msgs (types, constants, a DDS round trip) and tf2_msgs.

tf2_msgs is not on PyPI; scripts/install.sh builds a stand-in from Jazzy's TFMessage.msg where
none imports, and its type hash must be upstream's so real ROS 2 nodes accept our /tf.
"""

import json
import os
from pathlib import Path
import re
import sys
import threading
import time

import liteloc_msgs.msg
from liteloc_msgs.msg import LocalizationStatus
import liteloc_msgs.srv
from liteloc_msgs.srv import LoadMap
import pytest
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSDurabilityPolicy, QoSProfile, QoSReliabilityPolicy
from rosbags.typesys import get_typestore, Stores
import tf2_msgs.msg
from tf2_msgs.msg import TFMessage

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


def test_every_msg_and_srv_file_is_generated():
    names = sorted(p.stem for p in MSG_DIR.glob('*.msg'))
    assert names, 'no .msg files in msg/'
    for name in names:
        assert hasattr(liteloc_msgs.msg, name), f'liteloc_msgs.msg.{name} not generated'
    services = sorted(p.stem for p in (REPO / 'srv').glob('*.srv'))
    assert services == ['LoadMap']
    for name in services:
        assert hasattr(liteloc_msgs.srv, name), f'liteloc_msgs.srv.{name} not generated'


def test_localization_status_matches_its_definition():
    constants, fields = _msg_fields(MSG_DIR / 'LocalizationStatus.msg')
    for name, value in constants.items():
        assert getattr(LocalizationStatus, name) == value
    assert list(LocalizationStatus.get_fields_and_field_types()) == list(fields)
    assert LocalizationStatus.OK == 0 and LocalizationStatus.NO_MAP == 4
    assert LocalizationStatus.SOURCE_DENSE == 2 and LocalizationStatus.SOURCE_PRIOR == 3


def test_localization_status_field_types():
    # rosidl's names for the .msg primitive types used here
    rosidl_type = {'std_msgs/Header': 'std_msgs/Header', 'uint8': 'uint8', 'uint32': 'uint32',
                   'string': 'string', 'float32': 'float'}
    _, fields = _msg_fields(MSG_DIR / 'LocalizationStatus.msg')
    declared = {name: rosidl_type[type_] for name, type_ in fields.items()}
    assert LocalizationStatus.get_fields_and_field_types() == declared


def _status():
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


def _srv_parts(path: Path):
    """Parse a .srv file into ``(request fields, response fields)`` ``{name: type}``."""
    request, response = path.read_text().split('\n---\n')

    def fields(text):
        out = {}
        for line in text.splitlines():
            line = line.split('#', 1)[0].strip()
            if line:
                type_, name = line.split()
                out[name] = type_
        return out
    return fields(request), fields(response)


def test_load_map_service_matches_its_definition():
    request, response = _srv_parts(REPO / 'srv' / 'LoadMap.srv')
    rosidl_type = {'string': 'string', 'bool': 'boolean'}
    assert LoadMap.Request.get_fields_and_field_types() == \
        {k: rosidl_type[v] for k, v in request.items()} == {'path': 'string'}
    assert LoadMap.Response.get_fields_and_field_types() == \
        {k: rosidl_type[v] for k, v in response.items()}
    assert list(LoadMap.Response.get_fields_and_field_types()) == ['success', 'message']


#: Type hash of Jazzy's tf2_msgs/msg/TFMessage. Sources: rosbags 0.11.9's ROS2_JAZZY typestore
#: (``get_typestore(Stores.ROS2_JAZZY).hash_rihs01('tf2_msgs/msg/TFMessage')``) and a
#: published table of Jazzy type hashes; both give this value.
TF_MESSAGE_HASH = 'RIHS01_e369d0f05a23ae52508854b66f6aa0437f3449d652e8cbf22d5abe85d020f087'


def test_tf2_msgs_type_hash_is_upstreams():
    """Whether installed or built by scripts/install.sh, TFMessage hashes as upstream's."""
    assert get_typestore(Stores.ROS2_JAZZY).hash_rihs01('tf2_msgs/msg/TFMessage') == \
        TF_MESSAGE_HASH
    prefixes = [sys.prefix] + os.environ.get('AMENT_PREFIX_PATH', '').split(os.pathsep)
    described = [Path(p) / 'share/tf2_msgs/msg/TFMessage.json' for p in prefixes if p]
    described = [p for p in described if p.is_file()]
    assert described, 'tf2_msgs installs no type description'
    hashes = json.loads(described[0].read_text())['type_hashes']
    assert hashes[0] == {'type_name': 'tf2_msgs/msg/TFMessage', 'hash_string': TF_MESSAGE_HASH}
    assert list(tf2_msgs.msg.TFMessage.get_fields_and_field_types()) == ['transforms']


@pytest.mark.ros
def test_tf2_msgs_advertises_upstreams_hash_over_dds(monkeypatch):
    """The type hash a TFMessage publisher advertises in discovery is upstream's."""
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')

    context = Context()
    rclpy.init(context=context, domain_id=DOMAIN_ID + 20)
    try:
        node = rclpy.create_node('test_tf2_hash', context=context)
        node.create_publisher(TFMessage, '/tf', 10)
        deadline = time.monotonic() + 10.0
        while not node.get_publishers_info_by_topic('/tf') and time.monotonic() < deadline:
            time.sleep(0.05)
        info = node.get_publishers_info_by_topic('/tf')
        assert info and str(info[0].topic_type_hash) == TF_MESSAGE_HASH
    finally:
        rclpy.try_shutdown(context=context)
