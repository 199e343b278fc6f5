# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
A robot's rosbag2 recording (MCAP or sqlite3) read as a posed :class:`~.base.Dataset`.

:func:`read_bag` reads the bag with rosbags' ``AnyReader`` (plain messages, no ROS install):

- Images: ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage`` on ``image_topic`` (or on
  ``image_topic/compressed``, found by itself); intrinsics and distortion from the first
  ``CameraInfo`` on ``camera_info_topic`` (default: ``camera_info`` beside the image topic,
  ``/camera/image_raw`` -> ``/camera/camera_info``).
- Poses of the camera frame (the images' ``frame_id`` unless ``camera_frame`` is given) in
  ``map_frame``, from one of: the TF chain ``map_frame -> ... -> camera`` of ``/tf`` and
  ``/tf_static`` (:class:`~liteloc_ros.tf_buffer.TfBuffer`, interpolated per edge at the image
  stamp); a ``PoseStamped`` / ``PoseWithCovarianceStamped`` / ``Odometry`` topic giving the
  pose of ``pose_frame`` (default: the Odometry's ``child_frame_id``, else the camera) in
  the message's ``frame_id`` (taken into ``map_frame`` by TF when it differs), composed with
  the TF from that frame to the camera; a TUM file
  (``stamp tx ty tz qx qy qz qw``, the pose of ``pose_frame``, default the camera).
- Rules, in this order, each counted in the log: an image with no pose sample within
  ``pose_tolerance`` seconds on every time-varying link of its pose is dropped; an image
  whose variance of the Laplacian is below ``blur_threshold`` times the median over all
  images is dropped (0 keeps all); of the rest, an image is kept when the camera moved at
  least ``keyframe_distance`` metres or turned at least ``keyframe_angle`` degrees since the
  last kept one (0 and 0 keep every image). The thresholds are discussed in
  ``docs/decisions/mapping-inputs.md``.
- Optional depth (REP 118 ``16UC1`` millimetres or ``32FC1`` metres) with its own
  ``CameraInfo`` and ``frame_id``: the depth image nearest in time (within
  ``pose_tolerance``) to each kept image, placed relative to the colour camera by its own
  pose (``Frame.T_color_depth``), so unregistered depth works.

The kept images (compressed payloads as they are, raw images as PNG) and depth images
(16-bit PNG, millimetres) are written to ``out_dir`` so the mapping stages read files as for
any dataset. Bad input raises :class:`BagError` with one line naming the topic, frame or file.
"""

import argparse
from dataclasses import dataclass, field
from decimal import Decimal, InvalidOperation
import logging
from pathlib import Path
from typing import Any, Dict, List, Optional, Tuple

import cv2
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.typesys import get_typestore, Stores
from tqdm import tqdm

from .base import Dataset, DatasetError, Frame, NumberParser, read_lines
from ..camera import Camera
from ..geometry import invert_pose, make_pose, quat_to_rotmat, rotation_angle_deg
from ..msg_decode import camera_from_info, compressed_to_rgb, depth_to_metres, image_to_rgb
from ..tf_buffer import TfBuffer, TransformError

logger = logging.getLogger(__name__)

IMAGE = 'sensor_msgs/msg/Image'
COMPRESSED = 'sensor_msgs/msg/CompressedImage'
CAMERA_INFO = 'sensor_msgs/msg/CameraInfo'
TF_TOPICS = {'/tf': False, '/tf_static': True}
POSE_TYPES = ('geometry_msgs/msg/PoseStamped', 'geometry_msgs/msg/PoseWithCovarianceStamped',
              'nav_msgs/msg/Odometry')
#: Name of the pose stream's moving frame inside its own one-edge buffer.
_POSED = '<pose>'
#: Largest ``| |q| - 1 |`` of a quaternion accepted from a bag or TUM file.
QUAT_NORM_TOL = 1e-3


class BagError(DatasetError):
    """The bag cannot be mapped; the one-line message names the topic, frame or file."""


@dataclass
class BagConf:
    """
    What to read from a bag and which frames to keep (``liteloc-map --bag`` options).

    :param bag: rosbag2 directory (or a single ``.mcap`` / ``.db3`` file's directory).
    :param image_topic: colour images; ``<topic>/compressed`` is tried when it is absent.
    :param camera_info_topic: intrinsics; ``None``: ``camera_info`` beside the image topic.
    :param map_frame: frame the map is built in.
    :param camera_frame: optical frame of the images; ``None``: their ``frame_id``.
    :param pose_topic: PoseStamped / PoseWithCovarianceStamped / Odometry topic, or ``None``.
    :param poses_tum: TUM trajectory file, or ``None`` (not together with ``pose_topic``).
    :param pose_frame: frame whose pose ``pose_topic`` / ``poses_tum`` give.
    :param keyframe_distance: metres moved to keep a frame (0 with angle 0: keep all).
    :param keyframe_angle: degrees turned to keep a frame.
    :param blur_threshold: drop images below this fraction of the median sharpness.
    :param pose_tolerance: seconds between an image stamp and the nearest pose sample.
    :param depth_topic: REP 118 depth images, or ``None``.
    """

    bag: Path
    image_topic: str
    camera_info_topic: Optional[str] = None
    map_frame: str = 'map'
    camera_frame: Optional[str] = None
    pose_topic: Optional[str] = None
    poses_tum: Optional[Path] = None
    pose_frame: Optional[str] = None
    keyframe_distance: float = 0.05
    keyframe_angle: float = 5.0
    blur_threshold: float = 0.3
    pose_tolerance: float = 0.05
    depth_topic: Optional[str] = None

    def __post_init__(self):
        if self.pose_topic is not None and self.poses_tum is not None:
            raise BagError('give --pose-topic or --poses-tum, not both')
        for name in ('keyframe_distance', 'keyframe_angle', 'blur_threshold', 'pose_tolerance'):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise BagError(f"--{name.replace('_', '-')} must be a finite number >= 0, "
                               f'got {value}')


def add_arguments(parser: argparse.ArgumentParser) -> None:
    """Add the ``--bag`` options of ``liteloc-map`` (names fixed for outside tools)."""
    g = parser.add_argument_group('from a rosbag2 recording (--bag)')
    g.add_argument('--bag', type=Path, default=None, help='rosbag2 directory (MCAP or sqlite3)')
    g.add_argument('--image-topic', default=None,
                   help='Image or CompressedImage topic (T/compressed is found by itself)')
    g.add_argument('--camera-info-topic', default=None,
                   help='CameraInfo topic (default: camera_info beside the image topic)')
    g.add_argument('--map-frame', default='map', help='frame the map is built in')
    g.add_argument('--camera-frame', default=None,
                   help="camera optical frame (default: the images' frame_id)")
    poses = g.add_mutually_exclusive_group()
    poses.add_argument('--pose-topic', default=None,
                       help='PoseStamped / PoseWithCovarianceStamped / Odometry topic '
                            '(default: poses from the TF chain)')
    poses.add_argument('--poses-tum', type=Path, default=None,
                       help='TUM trajectory file: stamp tx ty tz qx qy qz qw')
    g.add_argument('--pose-frame', default=None,
                   help="frame the pose topic / TUM file gives (default: Odometry's "
                        'child_frame_id, else the camera frame)')
    g.add_argument('--keyframe-distance', type=float, default=0.05,
                   help='keep a frame after this many metres (0 with angle 0: keep all)')
    g.add_argument('--keyframe-angle', type=float, default=5.0,
                   help='keep a frame after this many degrees')
    g.add_argument('--blur-threshold', type=float, default=0.3,
                   help='drop frames below this fraction of the median sharpness (0: keep)')
    g.add_argument('--pose-tolerance', type=float, default=0.05,
                   help='seconds from an image to the nearest pose sample')
    g.add_argument('--depth-topic', default=None,
                   help='16UC1 (mm) / 32FC1 (m) depth images, CameraInfo beside them')


def conf_from_args(args: argparse.Namespace) -> 'BagConf':
    """
    :class:`BagConf` of parsed ``liteloc-map`` arguments.

    :raises BagError: ``--bag`` without ``--image-topic`` or an invalid value.
    """
    if args.image_topic is None:
        raise BagError('--bag needs --image-topic')
    return BagConf(bag=args.bag, image_topic=args.image_topic,
                   camera_info_topic=args.camera_info_topic, map_frame=args.map_frame,
                   camera_frame=args.camera_frame, pose_topic=args.pose_topic,
                   poses_tum=args.poses_tum, pose_frame=args.pose_frame,
                   keyframe_distance=args.keyframe_distance, keyframe_angle=args.keyframe_angle,
                   blur_threshold=args.blur_threshold, pose_tolerance=args.pose_tolerance,
                   depth_topic=args.depth_topic)


def _frame(name: str) -> str:
    return str(name).strip().lstrip('/')


def _stamp_ns(header: Any) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def sibling_topic(topic: str, name: str) -> str:
    """
    Topic ``name`` in the namespace of an image topic, as image_transport pairs them.

    ``/camera/image_raw`` and ``/camera/image_raw/compressed`` give ``/camera/camera_info``.
    """
    base = topic[:-len('/compressed')] if topic.endswith('/compressed') else topic
    parent = base.rsplit('/', 1)[0]
    return f'{parent}/{name}'


def rigid(position, quat_xyzw, what: str) -> np.ndarray:
    """
    4x4 transform of a position and an ``(x, y, z, w)`` quaternion, normalised.

    :raises BagError: NaN / infinite values or a quaternion whose norm is not 1 (naming
        ``what``).
    """
    values = np.array(list(position) + list(quat_xyzw), dtype=np.float64)
    if not np.all(np.isfinite(values)):
        raise BagError(f'{what}: NaN or infinite values')
    norm = float(np.linalg.norm(values[3:]))
    if abs(norm - 1.0) > QUAT_NORM_TOL:
        raise BagError(f'{what}: quaternion norm {norm:.6g}, expected 1')
    qx, qy, qz, qw = values[3:]
    return make_pose(quat_to_rotmat([qw, qx, qy, qz]), values[:3])


def sharpness(gray: np.ndarray) -> float:
    """Variance of the Laplacian of a grey image: low for blurred images."""
    return float(cv2.Laplacian(gray, cv2.CV_64F).var())


def read_tum(path: Path) -> List[Tuple[int, np.ndarray]]:
    """
    Poses of a TUM trajectory file: ``stamp tx ty tz qx qy qz qw`` per line, ``#`` comments.

    :param path: the file; stamps in seconds (read exactly, as decimals).
    :return: ``(stamp ns, T_map_frame)`` per line, in file order.
    :raises BagError: a missing file or a malformed line (naming ``file:line``).
    """
    parser = NumberParser(path)
    out = []
    try:
        lines = read_lines(path)
    except DatasetError as e:
        raise BagError(f'--poses-tum {e}') from None
    for lineno, line in enumerate(lines, 1):
        tokens = line.split()
        if not tokens or tokens[0].startswith('#'):
            continue
        if len(tokens) != 8:
            raise BagError(f'{path}:{lineno}: expected 8 values (stamp tx ty tz qx qy qz qw), '
                           f'got {len(tokens)}')
        try:
            stamp = int(Decimal(tokens[0]) * 1_000_000_000)
        except InvalidOperation:
            raise BagError(f'{path}:{lineno}: stamp {tokens[0]!r} is not a number') from None
        try:
            v = parser.numbers(tokens[1:], lineno)
        except DatasetError as e:
            raise BagError(str(e)) from None
        out.append((stamp, rigid(v[:3], v[3:], f'{path}:{lineno}')))
    if not out:
        raise BagError(f'{path}: no poses')
    return out


def _nearest_gap(stamps: np.ndarray, t: int) -> int:
    """Distance in ns from ``t`` to the nearest of sorted ``stamps``."""
    i = int(np.searchsorted(stamps, t))
    gaps = [abs(int(stamps[k]) - t) for k in (i - 1, i) if 0 <= k < len(stamps)]
    return min(gaps)


class _Poses:
    """Poses of any frame in the map frame at a stamp, from TF or from a pose stream + TF."""

    def __init__(self, tf: TfBuffer, tf_stamps: Dict[str, np.ndarray], tf_parent: Dict[str, str],
                 map_frame: str, tolerance_ns: int,
                 stream: Optional[List[Tuple[int, np.ndarray]]] = None,
                 pose_frame: Optional[str] = None, stream_frame: Optional[str] = None,
                 stream_name: str = '') -> None:
        self.tf, self.tf_stamps, self.tf_parent = tf, tf_stamps, tf_parent
        self.map_frame, self.tolerance_ns, self.pose_frame = map_frame, tolerance_ns, pose_frame
        self.stream = None
        self.base_chain: Optional[List[str]] = None
        if stream is not None:
            self.stream = TfBuffer()
            for stamp, T in stream:
                self.stream.add(map_frame, _POSED, stamp, T)
            self.stream_stamps = np.array(sorted(s for s, _ in stream), dtype=np.int64)
            if stream_frame and stream_frame != map_frame:
                try:       # poses in another frame (e.g. odom): TF takes them into the map
                    self.base_chain = tf.chain(map_frame, stream_frame)
                except TransformError as e:
                    raise BagError(f"{stream_name} gives poses in '{stream_frame}', not in "
                                   f"--map-frame '{map_frame}', and TF does not connect them "
                                   f'({e}); pass --map-frame {stream_frame}?') from None

    def chain(self, frame: str) -> List[str]:
        """TF frames the pose of ``frame`` goes through; BagError for a broken TF tree."""
        top = self.map_frame if self.stream is None else self.pose_frame
        try:
            return self.tf.chain(top, frame)
        except TransformError as e:
            raise BagError(f'TF: {e}') from None

    def _tf_ok(self, chain: List[str], t: int) -> bool:
        """Whether every dynamic TF edge of ``chain`` has a sample within the tolerance."""
        for a, b in zip(chain[:-1], chain[1:]):
            child = a if self.tf_parent.get(a) == b else b
            stamps = self.tf_stamps.get(child)
            if stamps is not None and _nearest_gap(stamps, t) > self.tolerance_ns:
                return False
        return True

    def at(self, frame: str, chain: List[str], t: int) -> Optional[np.ndarray]:
        """``T_map_frame`` at ``t``, or ``None`` without samples within the tolerance."""
        if not self._tf_ok(chain, t):
            return None
        try:
            if self.stream is None:
                return self.tf.lookup(self.map_frame, frame, t, self.tolerance_ns)
            if _nearest_gap(self.stream_stamps, t) > self.tolerance_ns:
                return None
            T_map_pose = self.stream.lookup(self.map_frame, _POSED, t, self.tolerance_ns)
            if self.base_chain is not None:
                if not self._tf_ok(self.base_chain, t):
                    return None
                T_map_pose = self.tf.lookup(self.map_frame, self.base_chain[-1], t,
                                            self.tolerance_ns) @ T_map_pose
            return T_map_pose @ self.tf.lookup(self.pose_frame, frame, t, self.tolerance_ns)
        except TransformError:
            return None


def _topics_line(reader: AnyReader) -> str:
    return ', '.join(f'{name} [{info.msgtype}]' for name, info in sorted(reader.topics.items()))


def _connections(reader: AnyReader, topic: str, types, what: str) -> list:
    conns = [c for c in reader.connections if c.topic == topic]
    if not conns:
        raise BagError(f"{what} topic '{topic}' is not in the bag (topics: "
                       f'{_topics_line(reader)})')
    bad = [c.msgtype for c in conns if c.msgtype not in types]
    if bad:
        raise BagError(f"{what} topic '{topic}' has type {bad[0]}, expected "
                       f"{' or '.join(types)}")
    return conns


def _image_connections(reader: AnyReader, topic: str) -> Tuple[str, list]:
    topics = {c.topic for c in reader.connections}
    if topic not in topics and topic + '/compressed' in topics:
        topic = topic + '/compressed'
    return topic, _connections(reader, topic, (IMAGE, COMPRESSED), 'image')


def _decode_rgb(msg: Any, msgtype: str) -> np.ndarray:
    return compressed_to_rgb(msg) if msgtype == COMPRESSED else image_to_rgb(msg)


@dataclass
class _Image:
    stamp: int
    frame_id: str
    sharpness: float


def _keyframes(poses: List[np.ndarray], distance: float, angle: float) -> List[int]:
    """Return the indices the distance / angle rule keeps (``T_map_cam`` poses; the first)."""
    kept: List[int] = []
    for i, T in enumerate(poses):
        if kept:
            last = poses[kept[-1]]
            moved = float(np.linalg.norm(T[:3, 3] - last[:3, 3]))
            turned = rotation_angle_deg(last[:3, :3].T @ T[:3, :3])
            if moved < distance and turned < angle:
                continue
        kept.append(i)
    return kept


def read_bag(conf: BagConf, out_dir: Path) -> Tuple[Dataset, Dict[str, Any]]:
    """
    Read a bag into a posed dataset of its kept frames (all ``'train'``).

    :param conf: topics, frames and rules.
    :param out_dir: directory the kept images (``images/``) and depth (``depth/``) go to.
    :return: the dataset (format ``'rosbag'``, root ``out_dir``) and the metadata for the
        map (bag, topics, pose source, rule counts, kept frames).
    :raises BagError: bad input, in one line naming the topic, frame or file.
    """
    bag = Path(conf.bag)
    if not bag.exists():
        raise BagError(f'{bag}: bag not found')
    typestore = get_typestore(Stores.ROS2_JAZZY)
    try:
        reader = AnyReader([bag], default_typestore=typestore)
        reader.open()
    except (AnyReaderError, OSError, ValueError) as e:
        raise BagError(f'{bag}: cannot open as a rosbag2 bag ({e})') from None
    try:
        return _read(reader, conf, bag, Path(out_dir))
    finally:
        reader.close()


@dataclass
class _Topics:
    """
    The topics :func:`read_bag` reads, each with its connections (``*_conns``).

    :param image: the image topic (``<topic>/compressed`` where the raw one is absent).
    :param info: its ``CameraInfo`` topic.
    :param depth_info: the depth images' ``CameraInfo`` topic (``None`` without depth).
    """

    image: str
    image_conns: list
    info: str
    info_conns: list
    tf_conns: list
    pose_conns: list
    depth_conns: list
    depth_info: Optional[str]
    depth_info_conns: list

    def connections(self) -> list:
        """Return every connection of the first pass."""
        return (self.image_conns + self.info_conns + self.tf_conns + self.pose_conns
                + self.depth_conns + self.depth_info_conns)


def _topics(reader: AnyReader, conf: BagConf) -> _Topics:
    """Find the topics of ``conf`` in the bag; BagError for a missing or mistyped one."""
    image_topic, image_conns = _image_connections(reader, conf.image_topic)
    info_topic = conf.camera_info_topic or sibling_topic(image_topic, 'camera_info')
    info_conns = _connections(reader, info_topic, (CAMERA_INFO,), 'CameraInfo')
    tf_conns = [c for c in reader.connections if c.topic in TF_TOPICS]
    pose_conns = []
    if conf.pose_topic is not None:
        pose_conns = _connections(reader, conf.pose_topic, POSE_TYPES, 'pose')
    depth_conns, depth_info_topic, depth_info_conns = [], None, []
    if conf.depth_topic is not None:
        depth_conns = _connections(reader, conf.depth_topic, (IMAGE,), 'depth')
        depth_info_topic = sibling_topic(conf.depth_topic, 'camera_info')
        depth_info_conns = _connections(reader, depth_info_topic, (CAMERA_INFO,),
                                        'depth CameraInfo')
    return _Topics(image_topic, image_conns, info_topic, info_conns, tf_conns, pose_conns,
                   depth_conns, depth_info_topic, depth_info_conns)


@dataclass
class _Scan:
    """
    What the first pass over the bag collects (the images' stamps, not their pixels).

    :param tf: the bag's transforms.
    :param tf_samples: the stamps of each dynamic child frame.
    :param tf_parent: the parent of each dynamic child frame.
    :param bad_tf: how many transforms were skipped as bad.
    :param stream: the pose topic's samples ``(stamp, T)``.
    :param odom_child: the ``child_frame_id`` of the pose topic's first Odometry.
    :param stream_frame: the ``frame_id`` of the pose topic's first message.
    :param first_size: the first image's size ``(width, height)``.
    :param images: one per image message.
    :param depth_stamps: ``(stamp, frame_id)`` per depth image.
    :param camera: the first ``CameraInfo`` of the colour camera.
    :param depth_camera: the first ``CameraInfo`` of the depth camera.
    """

    tf: TfBuffer = field(default_factory=TfBuffer)
    tf_samples: Dict[str, List[int]] = field(default_factory=dict)
    tf_parent: Dict[str, str] = field(default_factory=dict)
    bad_tf: int = 0
    stream: List[Tuple[int, np.ndarray]] = field(default_factory=list)
    odom_child: Optional[str] = None
    stream_frame: Optional[str] = None
    first_size: Optional[Tuple[int, int]] = None
    images: List[_Image] = field(default_factory=list)
    depth_stamps: List[Tuple[int, str]] = field(default_factory=list)
    camera: Optional[Camera] = None
    depth_camera: Optional[Camera] = None

    def add_image(self, msg: Any, msgtype: str, topic: str, need_sharpness: bool) -> None:
        """Keep an image's stamp and frame, decoding it for its size and sharpness if needed."""
        score = 0.0
        if need_sharpness or not self.images:
            try:
                rgb = _decode_rgb(msg, msgtype)
            except ValueError as e:
                raise BagError(f"image topic '{topic}': {e}") from None
            self.first_size = self.first_size or (rgb.shape[1], rgb.shape[0])
            score = sharpness(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
        self.images.append(_Image(_stamp_ns(msg.header), _frame(msg.header.frame_id), score))

    def add_transforms(self, msg: Any, topic: str) -> None:
        """Add a ``TFMessage``'s transforms (bad ones are counted and skipped)."""
        static = TF_TOPICS[topic]
        for ts in msg.transforms:
            parent, child = _frame(ts.header.frame_id), _frame(ts.child_frame_id)
            tr, q = ts.transform.translation, ts.transform.rotation
            stamp = _stamp_ns(ts.header)
            try:
                T = rigid((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w),
                          f"{topic} '{parent}' -> '{child}'")
            except BagError as e:
                self.bad_tf += 1
                if self.bad_tf == 1:
                    logger.warning('skipping bad transforms, first: %s', e)
                continue
            try:
                self.tf.add(parent, child, stamp, T, static=static)
            except ValueError as e:
                raise BagError(f'{topic}: {e}') from None
            if not static:
                self.tf_samples.setdefault(child, []).append(stamp)
                self.tf_parent[child] = parent

    def add_pose(self, msg: Any, msgtype: str, topic: str) -> None:
        """Add a sample of the pose topic (any of :data:`POSE_TYPES`)."""
        pose = msg.pose.pose if msgtype != POSE_TYPES[0] else msg.pose
        if msgtype == POSE_TYPES[2] and self.odom_child is None:
            self.odom_child = _frame(msg.child_frame_id)
        if self.stream_frame is None:
            self.stream_frame = _frame(msg.header.frame_id)
        p, q = pose.position, pose.orientation
        self.stream.append((_stamp_ns(msg.header),
                            rigid((p.x, p.y, p.z), (q.x, q.y, q.z, q.w),
                                  f"pose topic '{topic}' at {_stamp_ns(msg.header)} ns")))


def _scan(reader: AnyReader, conf: BagConf, topics: _Topics) -> _Scan:
    """First pass: read everything but the pixels of images past the first (unless blur)."""
    scan = _Scan()
    conns = topics.connections()
    total = sum(c.msgcount for c in conns)
    need_sharpness = conf.blur_threshold > 0
    for conn, _, raw in tqdm(reader.messages(connections=conns), total=total,
                             desc='read bag', unit='msg'):
        topic = conn.topic
        if topic == topics.image:
            scan.add_image(reader.deserialize(raw, conn.msgtype), conn.msgtype, topic,
                           need_sharpness)
        elif topic == topics.info and scan.camera is None:
            scan.camera = _camera(reader.deserialize(raw, conn.msgtype), topics.info)
        elif topic in TF_TOPICS:
            scan.add_transforms(reader.deserialize(raw, conn.msgtype), topic)
        elif conf.pose_topic is not None and topic == conf.pose_topic:
            scan.add_pose(reader.deserialize(raw, conn.msgtype), conn.msgtype, topic)
        elif conf.depth_topic is not None and topic == conf.depth_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            scan.depth_stamps.append((_stamp_ns(msg.header), _frame(msg.header.frame_id)))
        elif topic == topics.depth_info and scan.depth_camera is None:
            scan.depth_camera = _camera(reader.deserialize(raw, conn.msgtype), topics.depth_info)
    return scan


def _check_scan(scan: _Scan, topics: _Topics, conf: BagConf) -> str:
    """
    Check that the first pass found what mapping needs.

    :return: the camera frame (``conf.camera_frame``, else the images' ``frame_id``).
    :raises BagError: naming what is missing or inconsistent.
    """
    image_topic, info_topic = topics.image, topics.info
    if not scan.images:
        raise BagError(f"image topic '{image_topic}' has no messages")
    camera = scan.camera
    if camera is None:
        raise BagError(f"no CameraInfo message on '{info_topic}'")
    if scan.first_size != camera.size:
        raise BagError(f"image topic '{image_topic}': images are {scan.first_size[0]}x"
                       f"{scan.first_size[1]}, CameraInfo on '{info_topic}' says "
                       f'{camera.width}x{camera.height}')
    if conf.depth_topic is not None and scan.depth_camera is None:
        raise BagError(f"no CameraInfo message on '{topics.depth_info}' (for depth topic "
                       f"'{conf.depth_topic}')")
    if conf.pose_topic is not None and not scan.stream:
        raise BagError(f"pose topic '{conf.pose_topic}' has no messages")
    cam_frame = _frame(conf.camera_frame) if conf.camera_frame else scan.images[0].frame_id
    if not cam_frame:
        raise BagError(f"images on '{image_topic}' have an empty frame_id; give --camera-frame")
    return cam_frame


def _pose_source(scan: _Scan, topics: _Topics, conf: BagConf,
                 tum: Optional[List[Tuple[int, np.ndarray]]],
                 cam_frame: str) -> Tuple[_Poses, Dict[str, Any]]:
    """
    Choose where the images' poses come from: a TUM file, the pose topic, or TF alone.

    :return: the poses, and the source as the metadata reports it (kind, frames, TF chain).
    """
    if tum is not None:
        stream, source = tum, {'kind': 'tum', 'file': str(Path(conf.poses_tum).resolve())}
    elif conf.pose_topic is not None:
        stream = scan.stream
        source = {'kind': 'topic', 'topic': conf.pose_topic, 'frame_id': scan.stream_frame}
    else:
        source = {'kind': 'tf', 'topics': sorted({c.topic for c in topics.tf_conns})}
        stream = None
    pose_frame = None
    if stream is not None:
        pose_frame = _frame(conf.pose_frame or scan.odom_child or cam_frame)
        source['pose_frame'] = pose_frame
    tolerance_ns = int(round(conf.pose_tolerance * 1e9))
    tf_stamps = {c: np.array(sorted(s), dtype=np.int64) for c, s in scan.tf_samples.items()}
    poses = _Poses(scan.tf, tf_stamps, scan.tf_parent, _frame(conf.map_frame), tolerance_ns,
                   stream, pose_frame, scan.stream_frame if tum is None else None,
                   f"pose topic '{conf.pose_topic}'")
    source['tf_chain'] = poses.chain(cam_frame)
    return poses, source


def _select(images: List[_Image], T_map_cam: List[Optional[np.ndarray]], conf: BagConf,
            image_topic: str, what: str, bag: Path) -> Tuple[List[int], Dict[str, int], float]:
    """
    Apply the rules (a pose, sharpness, keyframe distance / angle) and log what they dropped.

    :param images: the first pass' images.
    :param T_map_cam: their poses (``None``: no pose within the tolerance).
    :param what: where the poses come from, for the error without any.
    :return: the indices kept, the counts dropped per rule, the median sharpness (0 unused).
    """
    posed = [i for i, T in enumerate(T_map_cam) if T is not None]
    if not posed:
        raise BagError(f"no image on '{image_topic}' has a pose within {conf.pose_tolerance:g} s "
                       f'({what}; images span {images[0].stamp * 1e-9:.3f} to '
                       f'{images[-1].stamp * 1e-9:.3f} s)')
    need_sharpness = conf.blur_threshold > 0
    median = float(np.median([im.sharpness for im in images])) if need_sharpness else 0.0
    sharp = [i for i in posed if images[i].sharpness >= conf.blur_threshold * median]
    if not sharp:
        raise BagError(f"every posed image on '{image_topic}' is blurred (variance of the "
                       f'Laplacian below {conf.blur_threshold:g} x median {median:.1f})')
    kept = [sharp[k] for k in _keyframes([T_map_cam[i] for i in sharp],
                                         conf.keyframe_distance, conf.keyframe_angle)]
    dropped = {'no_pose': len(images) - len(posed), 'blurred': len(posed) - len(sharp),
               'keyframe': len(sharp) - len(kept)}
    logger.info("bag %s: %d images on '%s'; dropped %d with no pose within %g s, %d blurred "
                '(variance of the Laplacian < %g x median %.1f), %d by keyframe distance %g m '
                '/ angle %g deg; kept %d', bag, len(images), image_topic, dropped['no_pose'],
                conf.pose_tolerance, dropped['blurred'], conf.blur_threshold, median,
                dropped['keyframe'], conf.keyframe_distance, conf.keyframe_angle, len(kept))
    return kept, dropped, median


def _read(reader: AnyReader, conf: BagConf, bag: Path,
          out_dir: Path) -> Tuple[Dataset, Dict[str, Any]]:
    """Read the bag in two passes (:func:`_scan`, :func:`_write_frames`); see :func:`read_bag`."""
    topics = _topics(reader, conf)
    tum = read_tum(Path(conf.poses_tum)) if conf.poses_tum is not None else None
    scan = _scan(reader, conf, topics)
    cam_frame = _check_scan(scan, topics, conf)
    poses, source = _pose_source(scan, topics, conf, tum, cam_frame)
    chain = source['tf_chain']
    images = scan.images
    T_map_cam = [poses.at(cam_frame, chain, im.stamp) for im in images]
    what = ('TF ' + ' -> '.join(chain) if poses.stream is None
            else f"{source['kind']} poses of '{poses.pose_frame}'")
    kept, dropped, median = _select(images, T_map_cam, conf, topics.image, what, bag)
    depth_for = _match_depth(scan.depth_stamps, [images[i].stamp for i in kept],
                             poses.tolerance_ns)
    frames = _write_frames(reader, topics.image_conns + topics.depth_conns, topics.image, conf,
                           out_dir, images, kept, T_map_cam, scan.camera, scan.depth_camera,
                           depth_for, scan.depth_stamps, poses)
    meta = {
        'bag': str(bag.resolve()),
        'image_topic': topics.image,
        'camera_info_topic': topics.info,
        'depth_topic': conf.depth_topic,
        'depth_camera_info_topic': topics.depth_info,
        'map_frame': _frame(conf.map_frame),
        'camera_frame': cam_frame,
        'pose_source': source,
        'rules': {'keyframe_distance_m': conf.keyframe_distance,
                  'keyframe_angle_deg': conf.keyframe_angle,
                  'blur_threshold': conf.blur_threshold, 'blur_median': median,
                  'pose_tolerance_s': conf.pose_tolerance},
        'images': len(images),
        'dropped': dropped,
        'frames_with_depth': sum(f.depth_path is not None for f in frames),
        'kept': [{'name': f.name, 'stamp_ns': images[i].stamp} for f, i in zip(frames, kept)],
    }
    return Dataset(root=out_dir, format='rosbag', frames=frames), meta


def _camera(msg: Any, topic: str) -> Camera:
    try:
        return camera_from_info(msg)
    except ValueError as e:
        raise BagError(f"CameraInfo on '{topic}': {e}") from None


def _match_depth(depth_stamps: List[Tuple[int, str]], stamps: List[int],
                 tolerance_ns: int) -> List[Optional[int]]:
    """Index of the depth image nearest in time to each stamp, if within the tolerance."""
    if not depth_stamps:
        return [None] * len(stamps)
    ds = np.array([s for s, _ in depth_stamps], dtype=np.int64)
    order = np.argsort(ds, kind='stable')
    sorted_ds = ds[order]
    out: List[Optional[int]] = []
    for t in stamps:
        i = int(np.searchsorted(sorted_ds, t))
        near = [k for k in (i - 1, i) if 0 <= k < len(sorted_ds)]
        k = min(near, key=lambda k: abs(int(sorted_ds[k]) - t))
        out.append(int(order[k]) if abs(int(sorted_ds[k]) - t) <= tolerance_ns else None)
    return out


def _is_identity(T: np.ndarray) -> bool:
    return bool(np.allclose(T, np.eye(4), atol=1e-9))


def _write_image(msg: Any, msgtype: str, stem: Path) -> Path:
    """
    Write an image message: a compressed payload as recorded, a raw image as PNG.

    :param msg: ``Image`` or ``CompressedImage``.
    :param msgtype: its type.
    :param stem: the path without its extension.
    :return: the path written.
    """
    if msgtype == COMPRESSED:
        path = stem.with_name(stem.name + ('.png' if 'png' in msg.format.lower() else '.jpg'))
        path.write_bytes(bytes(msg.data))      # the recorded payload, not re-encoded
    else:
        path = stem.with_name(stem.name + '.png')
        cv2.imwrite(str(path), cv2.cvtColor(image_to_rgb(msg), cv2.COLOR_RGB2BGR))
    return path


def _write_frames(reader: AnyReader, conns: list, image_topic: str, conf: BagConf,
                  out_dir: Path, images: List[_Image], kept: List[int],
                  T_map_cam: List[Optional[np.ndarray]], camera: Camera,
                  depth_camera: Optional[Camera], depth_for: List[Optional[int]],
                  depth_stamps: List[Tuple[int, str]], poses: _Poses) -> List[Frame]:
    """Second pass: write the kept images and their depth, and build the frames."""
    image_dir, depth_dir = out_dir / 'images', out_dir / 'depth'
    image_dir.mkdir(parents=True, exist_ok=True)
    want_image = {i: k for k, i in enumerate(kept)}
    want_depth = {d: k for k, d in enumerate(depth_for) if d is not None}
    if want_depth:
        depth_dir.mkdir(parents=True, exist_ok=True)
    image_paths: List[Optional[Path]] = [None] * len(kept)
    depth_paths: List[Optional[Path]] = [None] * len(kept)
    T_color_depth: List[Optional[np.ndarray]] = [None] * len(kept)
    chains: Dict[str, List[str]] = {}
    no_depth_pose = 0
    n_image = n_depth = 0
    total = sum(c.msgcount for c in conns)
    for conn, _, raw in tqdm(reader.messages(connections=conns), total=total,
                             desc='write frames', unit='msg'):
        if conn.topic == image_topic:
            index, n_image = n_image, n_image + 1
            if index not in want_image:
                continue
            k = want_image[index]
            msg = reader.deserialize(raw, conn.msgtype)
            if _stamp_ns(msg.header) != images[index].stamp:
                raise BagError(f"image topic '{image_topic}': the bag's message order changed "
                               'between two reads')
            image_paths[k] = _write_image(msg, conn.msgtype, image_dir / f'frame-{index:06d}')
        else:
            index, n_depth = n_depth, n_depth + 1
            if index not in want_depth:
                continue
            k = want_depth[index]
            stamp, frame = depth_stamps[index]
            msg = reader.deserialize(raw, conn.msgtype)
            if _stamp_ns(msg.header) != stamp:
                raise BagError(f"depth topic '{conf.depth_topic}': the bag's message order "
                               'changed between two reads')
            if not frame:
                raise BagError(f"depth images on '{conf.depth_topic}' have an empty frame_id")
            if frame not in chains:
                chains[frame] = poses.chain(frame)
            T_map_depth = poses.at(frame, chains[frame], stamp)
            if T_map_depth is None:
                no_depth_pose += 1
                continue
            try:
                depth = depth_to_metres(msg)
            except ValueError as e:
                raise BagError(f"depth topic '{conf.depth_topic}': {e}") from None
            path = depth_dir / f'frame-{kept[k]:06d}.depth.png'
            cv2.imwrite(str(path), np.clip(np.round(depth * 1000.0), 0, 65535).astype(np.uint16))
            depth_paths[k] = path
            T_color_depth[k] = invert_pose(T_map_cam[kept[k]]) @ T_map_depth
    if conf.depth_topic is not None:
        logger.info("depth '%s': %d of %d kept frames have depth (%d without a depth image "
                    'within %g s, %d without a pose of the depth camera)', conf.depth_topic,
                    sum(p is not None for p in depth_paths), len(kept),
                    sum(d is None for d in depth_for), conf.pose_tolerance, no_depth_pose)
    frames = []
    for k, i in enumerate(kept):
        T_cd = T_color_depth[k]
        registered = T_cd is None or (_is_identity(T_cd) and depth_camera == camera)
        frames.append(Frame(name=f'frame-{i:06d}', image_path=image_paths[k], camera=camera,
                            T_cw=invert_pose(T_map_cam[i]), split='train',
                            depth_path=depth_paths[k],
                            depth_camera=None if registered else depth_camera,
                            T_color_depth=None if registered else T_cd, depth_scale=0.001))
    return frames
