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
from dataclasses import dataclass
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


def _read(reader: AnyReader, conf: BagConf, bag: Path,
          out_dir: Path) -> Tuple[Dataset, Dict[str, Any]]:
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
    tum = read_tum(Path(conf.poses_tum)) if conf.poses_tum is not None else None

    tf = TfBuffer()
    tf_samples: Dict[str, List[int]] = {}
    tf_parent: Dict[str, str] = {}
    bad_tf = 0
    stream: List[Tuple[int, np.ndarray]] = []
    odom_child = stream_frame = first_size = None
    images: List[_Image] = []
    depth_stamps: List[Tuple[int, str]] = []
    camera = depth_camera = None
    conns = image_conns + info_conns + tf_conns + pose_conns + depth_conns + depth_info_conns
    total = sum(c.msgcount for c in conns)
    need_sharpness = conf.blur_threshold > 0
    for conn, _, raw in tqdm(reader.messages(connections=conns), total=total,
                             desc='read bag', unit='msg'):
        topic = conn.topic
        if topic == image_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            score = 0.0
            if need_sharpness or not images:
                try:
                    rgb = _decode_rgb(msg, conn.msgtype)
                except ValueError as e:
                    raise BagError(f"image topic '{image_topic}': {e}") from None
                first_size = first_size or (rgb.shape[1], rgb.shape[0])
                score = sharpness(cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
            images.append(_Image(_stamp_ns(msg.header), _frame(msg.header.frame_id), score))
        elif topic == info_topic and camera is None:
            camera = _camera(reader.deserialize(raw, conn.msgtype), info_topic)
        elif topic in TF_TOPICS:
            static = TF_TOPICS[topic]
            for ts in reader.deserialize(raw, conn.msgtype).transforms:
                parent, child = _frame(ts.header.frame_id), _frame(ts.child_frame_id)
                tr, q = ts.transform.translation, ts.transform.rotation
                stamp = _stamp_ns(ts.header)
                try:
                    T = rigid((tr.x, tr.y, tr.z), (q.x, q.y, q.z, q.w),
                              f"{topic} '{parent}' -> '{child}'")
                except BagError as e:
                    bad_tf += 1
                    if bad_tf == 1:
                        logger.warning('skipping bad transforms, first: %s', e)
                    continue
                try:
                    tf.add(parent, child, stamp, T, static=static)
                except ValueError as e:
                    raise BagError(f'{topic}: {e}') from None
                if not static:
                    tf_samples.setdefault(child, []).append(stamp)
                    tf_parent[child] = parent
        elif conf.pose_topic is not None and topic == conf.pose_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            pose = msg.pose.pose if conn.msgtype != POSE_TYPES[0] else msg.pose
            if conn.msgtype == POSE_TYPES[2] and odom_child is None:
                odom_child = _frame(msg.child_frame_id)
            if stream_frame is None:
                stream_frame = _frame(msg.header.frame_id)
            p, q = pose.position, pose.orientation
            stream.append((_stamp_ns(msg.header),
                           rigid((p.x, p.y, p.z), (q.x, q.y, q.z, q.w),
                                 f"pose topic '{topic}' at {_stamp_ns(msg.header)} ns")))
        elif conf.depth_topic is not None and topic == conf.depth_topic:
            msg = reader.deserialize(raw, conn.msgtype)
            depth_stamps.append((_stamp_ns(msg.header), _frame(msg.header.frame_id)))
        elif topic == depth_info_topic and depth_camera is None:
            depth_camera = _camera(reader.deserialize(raw, conn.msgtype), depth_info_topic)

    if not images:
        raise BagError(f"image topic '{image_topic}' has no messages")
    if camera is None:
        raise BagError(f"no CameraInfo message on '{info_topic}'")
    if first_size != camera.size:
        raise BagError(f"image topic '{image_topic}': images are {first_size[0]}x"
                       f"{first_size[1]}, CameraInfo on '{info_topic}' says "
                       f'{camera.width}x{camera.height}')
    if conf.depth_topic is not None and depth_camera is None:
        raise BagError(f"no CameraInfo message on '{depth_info_topic}' (for depth topic "
                       f"'{conf.depth_topic}')")
    if conf.pose_topic is not None and not stream:
        raise BagError(f"pose topic '{conf.pose_topic}' has no messages")
    cam_frame = _frame(conf.camera_frame) if conf.camera_frame else images[0].frame_id
    if not cam_frame:
        raise BagError(f"images on '{image_topic}' have an empty frame_id; give --camera-frame")
    if tum is not None:
        stream, source = tum, {'kind': 'tum', 'file': str(Path(conf.poses_tum).resolve())}
    elif conf.pose_topic is not None:
        source = {'kind': 'topic', 'topic': conf.pose_topic, 'frame_id': stream_frame}
    else:
        source = {'kind': 'tf', 'topics': sorted({c.topic for c in tf_conns})}
        stream = None
    pose_frame = None
    if stream is not None:
        pose_frame = _frame(conf.pose_frame or odom_child or cam_frame)
        source['pose_frame'] = pose_frame
    tolerance_ns = int(round(conf.pose_tolerance * 1e9))
    tf_stamps = {c: np.array(sorted(s), dtype=np.int64) for c, s in tf_samples.items()}
    poses = _Poses(tf, tf_stamps, tf_parent, _frame(conf.map_frame), tolerance_ns, stream,
                   pose_frame, stream_frame if tum is None else None,
                   f"pose topic '{conf.pose_topic}'")
    chain = poses.chain(cam_frame)
    source['tf_chain'] = chain

    T_map_cam = [poses.at(cam_frame, chain, im.stamp) for im in images]
    posed = [i for i, T in enumerate(T_map_cam) if T is not None]
    if not posed:
        what = ('TF ' + ' -> '.join(chain) if stream is None
                else f"{source['kind']} poses of '{pose_frame}'")
        raise BagError(f"no image on '{image_topic}' has a pose within {conf.pose_tolerance:g} s "
                       f'({what}; images span {images[0].stamp * 1e-9:.3f} to '
                       f'{images[-1].stamp * 1e-9:.3f} s)')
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

    depth_for = _match_depth(depth_stamps, [images[i].stamp for i in kept], tolerance_ns)
    frames = _write_frames(reader, image_conns + depth_conns, image_topic, conf, out_dir,
                           images, kept, T_map_cam, camera, depth_camera, depth_for,
                           depth_stamps, poses)
    meta = {
        'bag': str(bag.resolve()),
        'image_topic': image_topic,
        'camera_info_topic': info_topic,
        'depth_topic': conf.depth_topic,
        'depth_camera_info_topic': depth_info_topic,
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
            name = f'frame-{index:06d}'
            if conn.msgtype == COMPRESSED:
                ext = '.png' if 'png' in msg.format.lower() else '.jpg'
                path = image_dir / (name + ext)
                path.write_bytes(bytes(msg.data))      # the recorded payload, not re-encoded
            else:
                path = image_dir / (name + '.png')
                rgb = image_to_rgb(msg)
                cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            image_paths[k] = path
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
