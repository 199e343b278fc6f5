# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Posed frames written as a robot's rosbag2 recording, to check ``liteloc-map --bag`` against.

:func:`write_robot_bag` writes what a robot records, with plain rosbags messages (no ROS):
JPEG (or PNG) ``CompressedImage`` on ``/camera/image_raw/compressed``, ``CameraInfo`` on
``/camera/camera_info``, optional ``16UC1`` depth on ``/camera/depth/image_raw`` (registered,
in the colour optical frame) with its ``CameraInfo``, ``map -> odom -> base_link`` on ``/tf``
and the mounting ``base_link -> camera_link -> camera_optical_frame`` on ``/tf_static``
(:data:`T_BASE_LINK`, :data:`T_LINK_OPTICAL`: not the identity).

The ``/tf`` samples are stamped a quarter of the image period before and after each image
(twice the image rate, never at an image stamp). Each dynamic edge's two samples around an
image lie on one geodesic through the edge's value at the image stamp, so interpolating them
(linear translation, slerp) gives back the frame's pose exactly: the recovered camera poses
equal the input ones up to rounding. ``map -> odom`` drifts slowly (a rotation about z and a
translation growing with time), as a SLAM correction does.
"""

from pathlib import Path
from typing import Callable, Iterable, List, Optional, Sequence, Set, Tuple

import cv2
import numpy as np
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import get_typestore, Stores

from .base import Frame, read_depth, read_image
from ..geometry import interpolate_pose, invert_pose, make_pose, quat_to_rotmat, rotmat_to_quat
from ..geometry import so3_exp

IMAGE_TOPIC = '/camera/image_raw'
DEPTH_TOPIC = '/camera/depth/image_raw'
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
#: ``base_link -> camera_link``: 12 cm ahead, 3 cm left, 40 cm up, pitched down 10 degrees.
T_BASE_LINK = make_pose(so3_exp([0.0, np.radians(10.0), 0.0]), [0.12, 0.03, 0.40])
#: ``camera_link -> camera_optical_frame``: REP 103 optical axes, 1 cm to the side.
T_LINK_OPTICAL = make_pose(quat_to_rotmat([0.5, -0.5, 0.5, -0.5]), [0.0, -0.01, 0.0])


def drift(t_s: float) -> np.ndarray:
    """``T_map_odom`` after ``t_s`` seconds: 0.5 degrees and 1 cm per second."""
    return make_pose(so3_exp([0.0, 0.0, np.radians(0.5) * t_s]), [0.01 * t_s, -0.005 * t_s, 0.0])


class _Bag:
    """Connections and message builders of one bag being written."""

    def __init__(self, writer: Writer) -> None:
        self.ts = get_typestore(Stores.ROS2_JAZZY)
        self.writer = writer
        self.conns = {}

    def write(self, topic: str, msgtype: str, stamp: int, msg) -> None:
        if topic not in self.conns:
            self.conns[topic] = self.writer.add_connection(topic, msgtype, typestore=self.ts)
        self.writer.write(self.conns[topic], stamp, self.ts.serialize_cdr(msg, msgtype))

    def header(self, stamp: int, frame_id: str):
        t = self.ts.types
        return t['std_msgs/msg/Header'](
            stamp=t['builtin_interfaces/msg/Time'](sec=stamp // 1_000_000_000,
                                                   nanosec=stamp % 1_000_000_000),
            frame_id=frame_id)

    def camera_info(self, frame: Frame, stamp: int, frame_id: str):
        cam = frame.camera
        K = cam.K.copy()
        K[:2, 2] -= 0.5         # core (+0.5) pixel centres -> OpenCV/ROS convention
        d = np.concatenate([cam.dist, np.zeros(max(0, 5 - cam.dist.size))])
        t = self.ts.types
        roi = t['sensor_msgs/msg/RegionOfInterest'](x_offset=0, y_offset=0, height=0,
                                                    width=0, do_rectify=False)
        return t['sensor_msgs/msg/CameraInfo'](
            header=self.header(stamp, frame_id), height=cam.height, width=cam.width,
            distortion_model='plumb_bob' if d.size == 5 else 'rational_polynomial',
            d=d.astype(np.float64), k=K.reshape(-1).astype(np.float64),
            r=np.eye(3).reshape(-1), p=np.concatenate([K, np.zeros((3, 1))], 1).reshape(-1),
            binning_x=0, binning_y=0, roi=roi)

    def transform(self, parent: str, child: str, stamp: int, T: np.ndarray):
        t = self.ts.types
        w, x, y, z = rotmat_to_quat(T[:3, :3])
        return t['geometry_msgs/msg/TransformStamped'](
            header=self.header(stamp, parent), child_frame_id=child,
            transform=t['geometry_msgs/msg/Transform'](
                translation=t['geometry_msgs/msg/Vector3'](x=T[0, 3], y=T[1, 3], z=T[2, 3]),
                rotation=t['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w)))

    def odometry(self, stamp: int, T_odom_base: np.ndarray):
        t = self.ts.types
        w, x, y, z = rotmat_to_quat(T_odom_base[:3, :3])
        p = T_odom_base[:3, 3]
        pose = t['geometry_msgs/msg/Pose'](
            position=t['geometry_msgs/msg/Point'](x=p[0], y=p[1], z=p[2]),
            orientation=t['geometry_msgs/msg/Quaternion'](x=x, y=y, z=z, w=w))
        zero = t['geometry_msgs/msg/Vector3'](x=0.0, y=0.0, z=0.0)
        return t['nav_msgs/msg/Odometry'](
            header=self.header(stamp, 'odom'), child_frame_id='base_link',
            pose=t['geometry_msgs/msg/PoseWithCovariance'](pose=pose,
                                                           covariance=np.zeros(36)),
            twist=t['geometry_msgs/msg/TwistWithCovariance'](
                twist=t['geometry_msgs/msg/Twist'](linear=zero, angular=zero),
                covariance=np.zeros(36)))

    def tf(self, topic: str, stamp: int, transforms: List) -> None:
        msg = self.ts.types['tf2_msgs/msg/TFMessage'](transforms=transforms)
        self.write(topic, 'tf2_msgs/msg/TFMessage', stamp, msg)


def image_stamps(n: int, rate: float, start_ns: int) -> List[int]:
    """Stamp of image ``i``: ``start_ns + i / rate`` seconds, in ns."""
    return [start_ns + int(round(i * 1e9 / rate)) for i in range(n)]


def _write_tf_samples(bag: _Bag, stamp: int, quarter: int, s: float,
                      T_map_odom: Tuple[np.ndarray, np.ndarray],
                      T_odom_base: Tuple[np.ndarray, np.ndarray], dropped: Set[str],
                      odometry: bool) -> None:
    """
    Write the two ``/tf`` samples (and ``/odom`` messages) a quarter period around an image.

    :param bag: the bag being written.
    :param stamp: the image's stamp.
    :param quarter: a quarter of the image period (ns).
    :param s: the interpolation parameter a quarter period after the image, towards the
        neighbour (negative when the neighbour is the previous image).
    :param T_map_odom: ``map -> odom`` at the image and at its neighbour.
    :param T_odom_base: ``odom -> base_link`` at the image and at its neighbour.
    :param dropped: child frames whose edge is left out.
    :param odometry: also write ``nav_msgs/Odometry`` on ``/odom``.
    """
    for sign in (-1, 1):
        t = stamp + sign * quarter
        M = interpolate_pose(T_map_odom[0], T_map_odom[1], sign * s)
        B = interpolate_pose(T_odom_base[0], T_odom_base[1], sign * s)
        edges = [bag.transform('map', 'odom', t, M), bag.transform('odom', 'base_link', t, B)]
        bag.tf('/tf', t, [e for e in edges if e.child_frame_id not in dropped])
        if odometry:
            bag.write('/odom', 'nav_msgs/msg/Odometry', t, bag.odometry(t, B))


def _write_images(bag: _Bag, frame: Frame, stamp: int, blurred: bool, codec: str,
                  jpeg_quality: int, depth_frame: Optional[str]) -> None:
    """
    Write one frame's compressed image and CameraInfo, and its depth image with its own.

    :param bag: the bag being written.
    :param frame: the frame.
    :param stamp: its stamp.
    :param blurred: blur the image first (sigma 3 px).
    :param codec: ``'jpeg'`` or ``'png'``.
    :param jpeg_quality: JPEG quality.
    :param depth_frame: ``frame_id`` of the depth image, ``None`` for no depth.
    """
    rgb = read_image(frame.image_path)
    if blurred:
        rgb = cv2.GaussianBlur(rgb, (0, 0), 3.0)
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if codec == 'jpeg' else []
    ok, buf = cv2.imencode('.jpg' if codec == 'jpeg' else '.png',
                           cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params)
    if not ok:
        raise ValueError(f'{frame.image_path}: cannot encode as {codec}')
    t = bag.ts.types
    bag.write(IMAGE_TOPIC + '/compressed', 'sensor_msgs/msg/CompressedImage', stamp,
              t['sensor_msgs/msg/CompressedImage'](
                  header=bag.header(stamp, 'camera_optical_frame'),
                  format=f'rgb8; {codec} compressed bgr8', data=buf.reshape(-1)))
    bag.write('/camera/camera_info', 'sensor_msgs/msg/CameraInfo', stamp,
              bag.camera_info(frame, stamp, 'camera_optical_frame'))
    if depth_frame is None:
        return
    d = read_depth(frame)
    if d is None:
        raise ValueError(f'frame {frame.name} has no depth image')
    mm = np.clip(np.round(d * 1000.0), 0, 65535).astype('<u2')
    bag.write(DEPTH_TOPIC, 'sensor_msgs/msg/Image', stamp,
              t['sensor_msgs/msg/Image'](
                  header=bag.header(stamp, depth_frame),
                  height=mm.shape[0], width=mm.shape[1], encoding='16UC1',
                  is_bigendian=0, step=mm.shape[1] * 2,
                  data=mm.view(np.uint8).reshape(-1)))
    bag.write('/camera/depth/camera_info', 'sensor_msgs/msg/CameraInfo', stamp,
              bag.camera_info(frame, stamp, depth_frame))


def write_robot_bag(frames: Sequence[Frame], out: Path, rate: float = 10.0,
                    start_ns: int = 1_700_000_000_000_000_000, storage: str = 'mcap',
                    depth: bool = False, codec: str = 'jpeg', jpeg_quality: int = 95,
                    tf_gaps: Iterable[int] = (), blur: Iterable[int] = (),
                    drop_edges: Iterable[str] = (), odometry: bool = False,
                    depth_frame: str = 'camera_optical_frame',
                    T_color_depth: Optional[np.ndarray] = None,
                    progress: Optional[Callable] = None) -> Path:
    """
    Write posed frames as a robot bag (see the module doc for topics and frames).

    :param frames: frames in trajectory order; their ``T_cw`` are poses in ``map``.
    :param out: bag directory to create (must not exist).
    :param rate: image rate (Hz); ``/tf`` runs at twice this rate, off the image stamps.
    :param start_ns: stamp of the first image.
    :param storage: ``'mcap'`` or ``'sqlite3'``.
    :param depth: also write each frame's (registered) depth image as ``16UC1``.
    :param codec: ``'jpeg'`` or ``'png'`` (lossless: the decoded pixels equal the inputs).
    :param jpeg_quality: JPEG quality of the compressed images.
    :param tf_gaps: image indices around which no ``/tf`` sample is written (so they have no
        pose within a tolerance below a quarter period).
    :param blur: image indices written Gaussian-blurred (sigma 3 px).
    :param drop_edges: child frames (``'odom'``, ``'base_link'``) whose ``/tf`` edge is left
        out, to make a broken TF tree.
    :param odometry: also write ``nav_msgs/Odometry`` on ``/odom`` (``odom -> base_link``,
        at the ``/tf`` stamps).
    :param depth_frame: ``frame_id`` of the depth images.
    :param T_color_depth: ``/tf_static`` edge ``camera_optical_frame -> depth_frame`` when
        ``depth_frame`` is another frame (the depth pixels are written unchanged).
    :param progress: wraps the frame iterator (e.g. ``tqdm``), if given.
    :return: ``out``.
    """
    if storage not in STORAGES:
        raise ValueError(f"unknown storage '{storage}', expected one of {', '.join(STORAGES)}")
    if codec not in ('jpeg', 'png'):
        raise ValueError(f"unknown codec '{codec}', expected jpeg or png")
    if Path(out).exists():
        raise FileExistsError(f'{out} exists already; not overwriting it')
    stamps = image_stamps(len(frames), rate, start_ns)
    quarter = int(round(0.25e9 / rate))
    T_base_cam = T_BASE_LINK @ T_LINK_OPTICAL
    T_map_base = [invert_pose(f.T_cw) @ invert_pose(T_base_cam) for f in frames]
    T_map_odom = [drift((s - start_ns) * 1e-9) for s in stamps]
    T_odom_base = [invert_pose(M) @ B for M, B in zip(T_map_odom, T_map_base)]
    gaps, blurred, dropped = set(tf_gaps), set(blur), set(drop_edges)
    items = list(enumerate(frames))
    with Writer(Path(out), version=9, storage_plugin=STORAGES[storage]) as writer:
        bag = _Bag(writer)
        bag.tf('/tf_static', start_ns, [
            bag.transform('base_link', 'camera_link', start_ns, T_BASE_LINK),
            bag.transform('camera_link', 'camera_optical_frame', start_ns, T_LINK_OPTICAL)]
            + ([bag.transform('camera_optical_frame', depth_frame, start_ns, T_color_depth)]
               if depth_frame != 'camera_optical_frame' else []))
        for i, frame in (progress(items) if progress else items):
            j = i + 1 if i + 1 < len(frames) else i - 1     # the neighbour fixing the geodesic
            if i not in gaps:
                _write_tf_samples(bag, stamps[i], quarter, 0.25 if j > i else -0.25,
                                  (T_map_odom[i], T_map_odom[j]),
                                  (T_odom_base[i], T_odom_base[j]), dropped, odometry)
            _write_images(bag, frame, stamps[i], i in blurred, codec, jpeg_quality,
                          depth_frame if depth else None)
    return Path(out)
