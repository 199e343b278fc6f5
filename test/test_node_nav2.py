# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The node on a Nav2 robot, through real topics.

The camera mount and ``odom -> base`` from TF (a scripted ``/tf_static`` publisher),
``initialpose``, namespaces, the RViz outputs and logs on ``/rosout``.
"""

import logging
import math
import time

from geometry_msgs.msg import PoseWithCovarianceStamped, TransformStamped
from liteloc_msgs.msg import LocalizationStatus
from liteloc_ros.geometry import invert_pose, make_pose, pose_to_ros, so3_exp
from liteloc_ros.localization import LocalizerConfig
from liteloc_ros.ros.convert import (camera_to_info, make_header, pose_from_msg, pose_to_msg,
                                     rgb_to_image, stamp_to_ns)
from liteloc_ros.ros.environment import config_path
from liteloc_ros.ros.node import LocalizerNode, main, NODE_NAME
from liteloc_ros.ros.params import PARAMETERS
from liteloc_ros.ros.transforms import GATE_SIGMAS, matrix_to_transform, transform_to_matrix
from nav_msgs.msg import Odometry, Path as NavPath
from node_harness import CAM, DOMAINS, Harness, next_stamp, RGB, ScriptedLocalizer
import numpy as np
import pytest
from rcl_interfaces.msg import Log
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from sensor_msgs.msg import CameraInfo, Image, PointCloud2
from tf2_msgs.msg import TFMessage
import torch
import yaml

LATCHED = QoSProfile(depth=10, reliability=ReliabilityPolicy.RELIABLE,
                     durability=DurabilityPolicy.TRANSIENT_LOCAL)
# base_link -> camera_link -> camera_optical_frame, as robot_state_publisher sends a URDF's
T_BASE_LINK_CAMERA = make_pose(so3_exp([0.0, 0.1, 0.05]), [0.25, 0.02, 0.4])
T_CAMERA_OPTICAL = make_pose(so3_exp([-math.pi / 2, 0.0, 0.0]), [0.0, 0.01, 0.0])
T_BASE_OPTICAL = T_BASE_LINK_CAMERA @ T_CAMERA_OPTICAL


def _tf(parent: str, child: str, T: np.ndarray, stamp: int = 0) -> TransformStamped:
    return TransformStamped(header=make_header(stamp, parent), child_frame_id=child,
                            transform=matrix_to_transform(T))


def _send(harness: Harness, stamp: int, frame: str, prefix: str = '') -> None:
    """Send a CameraInfo and an image with the images' frame_id on ``<prefix>/camera/...``."""
    pubs = harness.extra_pubs(prefix)
    pubs['info'].publish(camera_to_info(CAM, make_header(stamp, frame)))
    time.sleep(0.02)
    pubs['image'].publish(rgb_to_image(RGB, make_header(stamp, frame)))


def _extra_pubs(self, prefix: str):
    if prefix not in self.extra:
        n = self.node
        self.extra[prefix] = {
            'info': n.create_publisher(CameraInfo, f'{prefix}/camera/camera_info', 10),
            'image': n.create_publisher(Image, f'{prefix}/camera/image_raw', 10),
            'odom': n.create_publisher(Odometry, f'{prefix}/odom', 10)}
    return self.extra[prefix]


Harness.extra_pubs = _extra_pubs


@pytest.fixture
def harness():
    """Give a harness that hosts the test's own nodes (namespaces, several nodes)."""
    h = Harness(next(DOMAINS))
    h.extra = {}
    yield h
    h.close()


def _host(harness: Harness, localizer, namespace: str = '', **params) -> LocalizerNode:
    return harness.host(LocalizerNode(
        localizer=localizer, context=harness.context, namespace=namespace,
        parameter_overrides=[Parameter(k, value=v) for k, v in params.items()]))


def _collect(harness: Harness, msg_type, topic: str, qos=10) -> list:
    sink = []
    harness.node.create_subscription(msg_type, topic, harness._on(sink), qos)
    return sink


def _wait_subscribed(harness: Harness, topic: str, timeout: float = 10.0) -> None:
    harness.wait_for(lambda: harness.node.count_subscribers(topic) > 0, timeout,
                     f'a subscriber of {topic}')
    time.sleep(0.3)


def test_camera_mount_from_tf_static_two_hops_and_odom_chain(harness):
    """A mount sent before the node started arrives; odom -> base_footprint -> base_link."""
    static_pub = harness.node.create_publisher(TFMessage, '/tf_static', LATCHED)
    loc = ScriptedLocalizer()
    node = _host(harness, loc, base_frame='base_link', publish_tf=True)
    assert node._settings.mount == 'tf'                  # identity base_from_camera: auto -> tf
    harness.wait_matched(10.0)
    # before any mount: the frame waits, and says for what
    stamp = next_stamp()
    _send(harness, stamp, 'camera_optical_frame')
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.WAITING_FOR_TRANSFORM
    assert 'base_link -> camera_optical_frame' in status.reason
    # the robot's static tree, then a second node that starts after it was sent
    static_pub.publish(TFMessage(transforms=[
        _tf('base_link', 'camera_link', T_BASE_LINK_CAMERA),
        _tf('camera_link', 'camera_optical_frame', T_CAMERA_OPTICAL),
        _tf('base_footprint', 'base_link', make_pose(np.eye(3), [0.0, 0.0, 0.1]))]))
    late = _host(harness, ScriptedLocalizer(), namespace='late', base_frame='base_link')
    late_statuses = _collect(harness, LocalizationStatus, '/late/liteloc/status', 100)
    _wait_subscribed(harness, '/late/camera/image_raw')
    T_odom_fp = make_pose(so3_exp([0.0, 0.0, 0.3]), [1.5, -0.5, 0.0])
    stamp = next_stamp()
    harness.tf_pub.publish(TFMessage(transforms=[
        _tf('odom', 'base_footprint', T_odom_fp, stamp - 50_000_000),
        _tf('odom', 'base_footprint', T_odom_fp, stamp + 50_000_000)]))
    time.sleep(0.3)
    t0 = time.time_ns()
    _send(harness, stamp, 'camera_optical_frame')
    _send(harness, stamp, 'camera_optical_frame', prefix='/late')
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK
    T_map_base = invert_pose(pose_from_msg(harness.pose_for(stamp, 5.0)))
    np.testing.assert_allclose(T_map_base, invert_pose(loc.T_cw) @ invert_pose(T_BASE_OPTICAL),
                               atol=1e-9)
    tf = harness.wait_for(lambda: next((t for r, t in reversed(harness.tf) if r > t0), None),
                          10.0, 'map -> odom')
    T_odom_base = T_odom_fp @ make_pose(np.eye(3), [0.0, 0.0, 0.1])
    np.testing.assert_allclose(transform_to_matrix(tf.transform) @ T_odom_base, T_map_base,
                               atol=1e-6)
    late_status = harness.wait_for(
        lambda: next((s for s in late_statuses if stamp_to_ns(s.header.stamp) == stamp), None),
        10.0, 'the late node status')
    assert late_status.status == LocalizationStatus.OK, late_status.reason
    assert late._mounts_logged['camera_optical_frame'] == \
        'base_link -> camera_link -> camera_optical_frame'


class GateRecorder(ScriptedLocalizer):
    """Records the prior and the prior gates each call saw."""

    def __init__(self) -> None:
        super().__init__()
        self.config = LocalizerConfig()
        self.gates = []

    def localize(self, image, camera, prior_T_cw=None, up=None):
        self.gates.append((self.config.prior.max_translation_m,
                           self.config.prior.max_rotation_deg))
        return super().localize(image, camera, prior_T_cw)


def _initialpose(T_map_base: np.ndarray, frame: str = 'map') -> PoseWithCovarianceStamped:
    msg = pose_to_msg(invert_pose(T_map_base), None, make_header(next_stamp(), frame))
    cov = np.zeros((6, 6))
    cov[0, 0] = cov[1, 1] = 0.25                           # what RViz sends
    cov[5, 5] = (math.pi / 12) ** 2
    msg.pose.covariance = cov.reshape(-1).tolist()
    return msg


def test_initialpose_seeds_the_next_frame_with_a_widened_gate(scripted):
    T_base_cam = make_pose(so3_exp([-1.2, 0.0, -1.2]), [0.2, 0.0, 0.5])
    position, quat = pose_to_ros(invert_pose(T_base_cam))       # T_base_cam as x, y, z, q
    harness, loc, node = scripted(localizer=GateRecorder(), base_frame='base_link',
                                  base_from_camera=[float(v) for v in (*position, *quat)])
    init_pub = harness.node.create_publisher(PoseWithCovarianceStamped, '/initialpose', 10)
    _wait_subscribed(harness, '/initialpose')
    base = LocalizerConfig().prior
    # a frame first, so that the unknown z / roll / pitch come from its pose
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    T_last = invert_pose(pose_from_msg(harness.pose_for(stamp, 10.0)))
    # in another frame: ignored, as AMCL does
    init_pub.publish(_initialpose(make_pose(np.eye(3), [5.0, 5.0, 0.0]), frame='odom'))
    T_init = make_pose(so3_exp([0.0, 0.0, 0.8]), [2.0, 1.0, 0.0])
    init_pub.publish(_initialpose(T_init))
    harness.wait_for(lambda: node._priors.initial is not None, 5.0, 'the initial pose')
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 10.0)
    _, _, prior_T_cw = loc.calls[-1]
    T_map_cam = invert_pose(prior_T_cw)
    T_map_base = T_map_cam @ invert_pose(node._settings.T_base_cam)
    np.testing.assert_allclose(T_map_base[:2, 3], [2.0, 1.0], atol=1e-9)   # x, y given
    assert T_map_base[2, 3] == pytest.approx(T_last[2, 3], abs=1e-9)       # z from the last
    assert loc.gates[-1] == pytest.approx((base.max_translation_m + GATE_SIGMAS * math.sqrt(0.5),
                                           base.max_rotation_deg + GATE_SIGMAS * 15.0))
    # one frame only: the next one has no prior and today's gates again
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 10.0)
    assert loc.calls[-1][2] is None
    assert loc.gates[-1] == (base.max_translation_m, base.max_rotation_deg)
    assert loc.config.prior == base


def test_initialpose_needs_base_frame_and_prior_frame_base(scripted):
    harness, loc, node = scripted()                          # no base_frame
    init_pub = harness.node.create_publisher(PoseWithCovarianceStamped, '/initialpose', 10)
    _wait_subscribed(harness, '/initialpose')
    init_pub.publish(_initialpose(make_pose(np.eye(3), [1.0, 0.0, 0.0])))
    time.sleep(0.5)
    assert node._priors.initial is None
    # prior_frame: base: the prior topic carries the base, the mount gives the camera
    harness2, loc2, node2 = scripted(base_frame='base_link', prior_frame='base',
                                     base_from_camera=[0.1, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0])
    stamp = next_stamp()
    T_map_base = make_pose(so3_exp([0.0, 0.0, 0.5]), [3.0, 2.0, 0.0])
    harness2.prior_pub.publish(pose_to_msg(invert_pose(T_map_base), None,
                                           make_header(stamp, 'map')))
    time.sleep(0.3)
    harness2.send(RGB, CAM, stamp)
    harness2.status_for(stamp, 10.0)
    T_map_cam = invert_pose(loc2.calls[-1][2])
    np.testing.assert_allclose(T_map_cam, T_map_base @ node2._settings.T_base_cam, atol=1e-9)


def test_two_namespaced_nodes_side_by_side(harness):
    """``__ns`` moves every relative topic; each node publishes map -> its own odom."""
    nodes, locs, poses = {}, {}, {}
    for i, ns in enumerate(('robot1', 'robot2')):
        locs[ns] = ScriptedLocalizer(name=ns)
        locs[ns].T_cw = make_pose(so3_exp([0.0, 0.1 * i, 0.0]), [float(i), 0.0, 1.0])
        nodes[ns] = _host(harness, locs[ns], namespace=ns, base_frame=f'{ns}/base_link',
                          odom_frame=f'{ns}/odom', publish_tf=True,
                          base_from_camera=[0.0, 0.0, 0.3, 0.0, 0.0, 0.0, 1.0])
        poses[ns] = _collect(harness, PoseWithCovarianceStamped, f'/{ns}/liteloc/pose', LATCHED)
        harness.extra_pubs(f'/{ns}')
    for ns in nodes:
        _wait_subscribed(harness, f'/{ns}/camera/image_raw')
        _wait_subscribed(harness, f'/{ns}/odom')
    assert harness.node.count_subscribers('/camera/image_raw') == 0
    stamp = next_stamp()
    for ns in nodes:
        odom = Odometry(header=make_header(stamp, f'{ns}/odom'), child_frame_id=f'{ns}/base_link')
        odom.pose.pose.orientation.w = 1.0
        harness.extra_pubs(f'/{ns}')['odom'].publish(odom)
    time.sleep(0.3)
    for ns in nodes:
        _send(harness, stamp, 'cam', prefix=f'/{ns}')
    for ns in nodes:
        pose = harness.wait_for(lambda: next(iter(poses[ns]), None), 10.0, f'{ns} pose')
        T_expected = invert_pose(locs[ns].T_cw) @ invert_pose(nodes[ns]._settings.T_base_cam)
        np.testing.assert_allclose(invert_pose(pose_from_msg(pose)), T_expected, atol=1e-9)
    children = harness.wait_for(lambda: {t.child_frame_id for _, t in harness.tf} >=
                                {'robot1/odom', 'robot2/odom'} or None, 10.0, 'both map -> odom')
    assert children


class MapStub(ScriptedLocalizer):
    """A scripted localizer whose map has a field of 300 Gaussians."""

    def __init__(self) -> None:
        super().__init__()
        rng = np.random.default_rng(4)
        field = type('Field', (), {
            'means': torch.from_numpy(rng.normal(size=(300, 3)).astype(np.float32)),
            'opacity_logits': torch.from_numpy(rng.normal(size=300).astype(np.float32))})()
        self.map = type('Map', (), {'meta': {}, 'field': field})()


def test_map_cloud_path_and_logs_on_rosout(scripted):
    harness, loc, node = scripted(localizer=MapStub(), map_cloud_points=120)
    logs = _collect(harness, Log, '/rosout', QoSProfile(depth=1000))
    # transient local: a subscriber that joins after activation still gets the cloud
    clouds = _collect(harness, PointCloud2, '/localizer/map_cloud', LATCHED)
    paths = _collect(harness, NavPath, '/localizer/path', 10)
    cloud = harness.wait_for(lambda: next(iter(clouds), None), 10.0, 'the map cloud')
    assert cloud.header.frame_id == 'map' and cloud.width * cloud.height == 120
    assert [f.name for f in cloud.fields] == ['x', 'y', 'z', 'intensity']
    points = np.frombuffer(bytes(cloud.data), '<f4').reshape(-1, 4)
    means = loc.map.field.means.numpy()
    assert all(np.any(np.all(means == p[:3], axis=1)) for p in points)     # real centres
    assert np.all((points[:, 3] > 0) & (points[:, 3] < 1))                  # opacity
    _wait_subscribed(harness, '/localizer/path')
    for _ in range(2):
        stamp = next_stamp()
        harness.send(RGB, CAM, stamp)
        harness.status_for(stamp, 10.0)
    path = harness.wait_for(lambda: next((p for p in paths if len(p.poses) == 2), None), 10.0,
                            'a path of two poses')
    assert path.header.frame_id == 'map'
    time.sleep(0.5)
    logging.getLogger('liteloc_ros.localization.localizer').info('ready: 300 Gaussians')
    entry = harness.wait_for(lambda: next((m for m in logs if 'ready: 300 Gaussians' in m.msg),
                                          None), 10.0, 'the core log on /rosout')
    assert entry.name == 'localizer' and entry.level == Log.INFO
    logging.getLogger('liteloc_ros.ros.bag').warning('a warning')
    entry = harness.wait_for(lambda: next((m for m in logs if 'a warning' in m.msg), None),
                             10.0, 'a warning on /rosout')
    assert entry.level == Log.WARN


def test_help_lists_every_parameter_with_default_and_description(capsys):
    with pytest.raises(SystemExit) as e:
        main(['--help'])
    assert e.value.code == 0
    text = capsys.readouterr().out
    flat = ' '.join(text.split())
    for spec in PARAMETERS:
        assert f'{spec.name} ({type(spec.default).__name__}) = {spec.default!r}' in text
        assert ' '.join(spec.description.split()) in flat


def test_rviz_config_shows_the_outputs_with_matching_qos():
    """The shipped RViz view subscribes where the node publishes, the cloud transient local."""
    rviz = yaml.safe_load(config_path('liteloc.rviz').read_text())['Visualization Manager']
    displays = {d['Class'].split('/')[-1]: d for d in rviz['Displays']}
    defaults = {spec.name: spec.default for spec in PARAMETERS}
    cloud = displays['PointCloud2']['Topic']
    assert cloud['Value'] == f'/{NODE_NAME}/map_cloud'
    assert cloud['Durability Policy'] == 'Transient Local'
    assert displays['PoseWithCovariance']['Topic']['Value'] == '/' + defaults['pose_topic']
    assert displays['Path']['Topic']['Value'] == f'/{NODE_NAME}/path'
    assert displays['Image']['Topic']['Value'] == f'/{NODE_NAME}/debug_image'
    assert 'TF' in displays and rviz['Global Options']['Fixed Frame'] == defaults['map_frame']
    tool = next(t for t in rviz['Tools'] if t['Class'].endswith('SetInitialPose'))
    assert tool['Topic']['Value'] == '/initialpose'


class InlierStub(ScriptedLocalizer):
    """A scripted result with one inlier match, at the centre of the working image."""

    def localize(self, image, camera, prior_T_cw=None, up=None):
        result = super().localize(image, camera, prior_T_cw)
        working = camera.undistorted()
        X_cam = working.unproject(np.array([[16.5, 12.5]]), depth=np.array([2.0]))
        result.inliers_uv = np.array([[16.5, 12.5]])
        result.inliers_xyz = (X_cam - self.T_cw[:3, 3]) @ self.T_cw[:3, :3]     # world point
        result.working_camera = working
        return result


def test_debug_image_only_while_subscribed(scripted):
    harness, loc, node = scripted(localizer=InlierStub(), debug_rate=50.0)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 10.0)
    assert node.debug_images == 0                        # nobody listens: nothing drawn
    images = _collect(harness, Image, '/localizer/debug_image', 10)
    _wait_subscribed(harness, '/localizer/debug_image')
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    image = harness.wait_for(lambda: next(iter(images), None), 10.0, 'a debug image')
    assert (image.width, image.height, image.header.frame_id) == (32, 24, 'cam')
    assert stamp_to_ns(image.header.stamp) == stamp
    rgb = np.frombuffer(bytes(image.data), np.uint8).reshape(24, 32, 3)
    q, _ = CAM.project(CAM.undistorted().unproject(np.array([[16.5, 12.5]])))
    col, row = np.round(q[0] - 0.5).astype(int)
    assert tuple(rgb[row, col]) == (0, 255, 0)           # the inlier's query pixel, in green
    assert node.debug_images == 1
