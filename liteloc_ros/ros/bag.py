# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
``liteloc-bag``: write datasets as rosbag2 bags, and replay bags through the localizer node.

``from-dataset DATASET OUT`` writes ``/camera/image_raw`` (``rgb8``; with ``--compressed``
``/camera/image_raw/compressed``, ``sensor_msgs/CompressedImage`` JPEG or PNG as
image_transport's ``compressed`` plugin writes it), ``/camera/camera_info`` and
``/liteloc/ground_truth`` (``PoseStamped``, camera in map) at a fixed rate, as rosbag2
metadata version 9 (Jazzy) in MCAP or sqlite3. The frame names travel in the bag's
``custom_data`` (key ``liteloc.frames``) so results can name frames as ``liteloc-eval`` does.

``replay-eval BAG --map M`` starts the ``localizer`` node as its own process (or attaches to
a running one), waits until it subscribes, plays the bag through real topics with the bag's
timing, records ``/liteloc/pose`` and ``/liteloc/status`` and scores them against the ground
truth. The player publishes the serialized bytes read from the bag, with the header stamp
rewritten to the wall-clock send time: latency is receipt time minus stamp, and loops of one
bag get distinct stamps. A bag with compressed images starts the node with
``image_transport:=compressed``. With ``-p base_frame:=...`` (and ``base_from_camera``) the
node publishes the base pose and the ground truth is moved to the base the same way. The
summary adds ``liteloc-eval``'s covariance report (coverage of the 95 % ellipsoid, NEES).
"""

import argparse
from dataclasses import asdict, dataclass, field
import importlib
import json
import logging
import math
from pathlib import Path
import struct
import subprocess
import threading
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence

from geometry_msgs.msg import PoseStamped, PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import QoSProfile
from rclpy.serialization import deserialize_message, serialize_message
from rclpy.signals import SignalHandlerOptions
from rosbags.rosbag2 import Reader, ReaderError, StoragePlugin, Writer, WriterError
from rosbags.typesys import get_typestore, Stores
import yaml

from . import live
from .convert import (camera_to_info, COMPRESSED_CODECS, make_header, pose_from_msg,
                      pose_stamped, rgb_to_compressed, rgb_to_image, stamp_to_ns)
from .environment import ros_environment, use_shm_profile
from .node_eval import (CAMERA_INFO_TOPIC, COMPRESSED_TOPIC, format_summary, FrameRecord,
                        IMAGE_TOPIC, json_frame, node_command, param_values, POSE_TOPIC,
                        process_cpu_s, Recorder, score, scoring_frame, SETTLE_S, STATUS_TOPIC,
                        stop_node, summarize, wait_until)
from ..datasets import FORMATS, load_dataset, read_image
from ..localization.evaluate import write_plots

logger = logging.getLogger(__name__)

GROUND_TRUTH_TOPIC = '/liteloc/ground_truth'
FRAMES_KEY = 'liteloc.frames'
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
#: Message types whose serialized form starts with a ``std_msgs/Header`` (stamp at byte 4).
HEADER_FIRST = {'sensor_msgs/msg/Image', 'sensor_msgs/msg/CameraInfo',
                'sensor_msgs/msg/CompressedImage', 'geometry_msgs/msg/PoseStamped',
                'geometry_msgs/msg/PoseWithCovarianceStamped'}


# --- from-dataset ------------------------------------------------------------------------------
def from_dataset(dataset: Path, out: Path, storage: str = 'mcap', split: str = 'test',
                 rate: float = 1.0, fmt: str = 'auto', start_ns: Optional[int] = None,
                 camera_frame: str = 'camera_optical_frame', map_frame: str = 'map',
                 limit: Optional[int] = None, compressed: Optional[str] = None,
                 jpeg_quality: int = 95) -> Path:
    """
    Write the frames of a dataset split as a rosbag2 bag.

    :param dataset: dataset root (any layout ``load_dataset`` reads).
    :param out: bag directory to create (must not exist).
    :param storage: ``'mcap'`` or ``'sqlite3'``.
    :param split: ``'train'`` or ``'test'``.
    :param rate: frames per second; frame ``i`` is stamped ``start_ns + i / rate``.
    :param fmt: dataset format, ``'auto'`` to detect.
    :param start_ns: stamp of the first frame (default: now).
    :param camera_frame: ``frame_id`` of images and ``CameraInfo``.
    :param map_frame: ``frame_id`` of the ground truth.
    :param limit: write at most this many frames.
    :param compressed: ``'jpeg'`` or ``'png'``: write ``sensor_msgs/CompressedImage`` on
        ``/camera/image_raw/compressed`` instead of raw images.
    :param jpeg_quality: JPEG quality (1-100).
    :return: the bag directory.
    """
    if storage not in STORAGES:
        raise ValueError(f"unknown storage '{storage}', expected one of {', '.join(STORAGES)}")
    if not rate > 0:
        raise ValueError(f'rate must be positive, got {rate}')
    if compressed is not None and compressed not in COMPRESSED_CODECS:
        raise ValueError(f"unknown codec '{compressed}', expected one of "
                         f"{', '.join(COMPRESSED_CODECS)}")
    if Path(out).exists():
        raise FileExistsError(f'{out} exists already; not overwriting it')
    frames = load_dataset(dataset, fmt).split(split)[:limit]
    if not frames:
        raise ValueError(f"dataset {dataset} has no '{split}' frames")
    start_ns = time.time_ns() if start_ns is None else int(start_ns)
    typestore = get_typestore(Stores.ROS2_JAZZY)
    t0 = time.monotonic()
    with Writer(Path(out), version=9, storage_plugin=STORAGES[storage]) as writer:
        info_conn = writer.add_connection(CAMERA_INFO_TOPIC, 'sensor_msgs/msg/CameraInfo',
                                          typestore=typestore)
        if compressed:
            image_conn = writer.add_connection(COMPRESSED_TOPIC,
                                               'sensor_msgs/msg/CompressedImage',
                                               typestore=typestore)
        else:
            image_conn = writer.add_connection(IMAGE_TOPIC, 'sensor_msgs/msg/Image',
                                               typestore=typestore)
        gt_conn = writer.add_connection(GROUND_TRUTH_TOPIC, 'geometry_msgs/msg/PoseStamped',
                                        typestore=typestore)
        for i, frame in enumerate(frames):
            stamp = start_ns + int(round(i * 1e9 / rate))
            rgb = read_image(frame.image_path)
            if (rgb.shape[1], rgb.shape[0]) != frame.camera.size:
                raise ValueError(f'{frame.image_path}: image is {rgb.shape[1]}x{rgb.shape[0]}, '
                                 f'camera says {frame.camera.width}x{frame.camera.height}')
            header = make_header(stamp, camera_frame)
            writer.write(info_conn, stamp, serialize_message(camera_to_info(frame.camera,
                                                                            header)))
            image = (rgb_to_compressed(rgb, header, compressed, jpeg_quality) if compressed
                     else rgb_to_image(rgb, header))
            writer.write(image_conn, stamp, serialize_message(image))
            writer.write(gt_conn, stamp, serialize_message(
                pose_stamped(frame.T_cw, make_header(stamp, map_frame))))
        writer.set_custom_data(FRAMES_KEY, json.dumps([f.name for f in frames]))
    logger.info('wrote %d frames of %s (%s) to %s in %.1f s', len(frames), dataset, split, out,
                time.monotonic() - t0)
    return Path(out)


def bag_frame_names(bag: Path) -> List[str]:
    """Frame names stored by :func:`from_dataset` (empty for other bags)."""
    meta = yaml.safe_load((Path(bag) / 'metadata.yaml').read_text())
    custom = meta.get('rosbag2_bagfile_information', {}).get('custom_data') or {}
    return json.loads(custom[FRAMES_KEY]) if FRAMES_KEY in custom else []


# --- replay-eval -------------------------------------------------------------------------------
def _restamp(data: bytes, stamp_ns: int) -> bytes:
    """Replace the header stamp (bytes 4-12 of the CDR) of a serialized message."""
    if len(data) < 12 or data[1] not in (0, 1):
        raise ValueError('not a CDR-encoded message')
    fmt = '<iI' if data[1] == 1 else '>iI'
    return data[:4] + struct.pack(fmt, stamp_ns // 1_000_000_000, stamp_ns % 1_000_000_000) \
        + data[12:]


def _message_class(msgtype: str) -> type:
    pkg, _, name = msgtype.split('/')
    return getattr(importlib.import_module(f'{pkg}.msg'), name)


class _Player:
    """An rclpy node in its own context that publishes raw bag messages and records results."""

    def __init__(self, connections: Iterable[Any], pose_topic: str, status_topic: str) -> None:
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('liteloc_player', context=self.context)
        self.recorder = Recorder()
        qos = QoSProfile(depth=100)
        self.publishers = {c.topic: self.node.create_publisher(_message_class(c.msgtype),
                                                               c.topic, 10)
                           for c in connections}
        self.node.create_subscription(LocalizationStatus, status_topic,
                                      self.recorder.on_status, qos)
        self.node.create_subscription(PoseWithCovarianceStamped, pose_topic,
                                      self.recorder.on_pose, qos)
        self.status_topic, self.pose_topic = status_topic, pose_topic
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(self.node)
        self.thread = threading.Thread(target=self.executor.spin, name='liteloc-player',
                                       daemon=True)
        self.thread.start()

    def matched(self, topics: Sequence[str]) -> bool:
        """Whether the node subscribes to ``topics`` and we hear its status and pose."""
        return (all(self.publishers[t].get_subscription_count() > 0 for t in topics)
                and self.node.count_publishers(self.status_topic) > 0
                and self.node.count_publishers(self.pose_topic) > 0)

    def close(self) -> None:
        """Stop spinning and shut the context down (executor first, then the node)."""
        self.executor.shutdown()
        self.thread.join()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


@dataclass
class _BagContents:
    """
    What ``replay-eval`` reads of a bag before it plays it.

    :param connections: the connections to play (all but the ground truth's).
    :param gt: ground truth, image stamp (ns) -> ``T_cw``.
    :param start: time of the bag's first message (ns).
    :param duration: the bag's duration (ns).
    :param image_topic: the image topic played (raw or compressed).
    :param names: frame names stored by :func:`from_dataset` (empty for other bags).
    """

    connections: List[Any]
    gt: Dict[int, np.ndarray]
    start: int
    duration: int
    image_topic: str
    names: List[str]


def _read_bag(bag: Path) -> _BagContents:
    """
    Read what ``replay-eval`` needs of a bag before playing it: connections, ground truth.

    :param bag: the bag to play.
    :return: its contents.
    :raises ValueError: when it has neither image topic.
    """
    names = bag_frame_names(bag)
    with Reader(bag) as reader:
        connections = [c for c in reader.connections if c.topic != GROUND_TRUTH_TOPIC]
        gt_conns = [c for c in reader.connections if c.topic == GROUND_TRUTH_TOPIC]
        gt = {stamp_to_ns(m.header.stamp): pose_from_msg(m) for m in
              (deserialize_message(d, PoseStamped) for _, _, d in reader.messages(gt_conns))}
        bag_start, bag_duration = reader.start_time, reader.duration
    topics = [c.topic for c in connections]
    image_topic = next((t for t in (IMAGE_TOPIC, COMPRESSED_TOPIC) if t in topics), None)
    if image_topic is None:
        raise ValueError(f'{bag} has no {IMAGE_TOPIC} or {COMPRESSED_TOPIC} topic')
    return _BagContents(connections, gt, bag_start, bag_duration, image_topic, names)


@dataclass
class _Playback:
    """
    What one replay sent, before scoring.

    :param sent: one record per image sent.
    :param orig_stamp: the stamp an image was sent with -> its stamp in the bag.
    :param timed_out: the timeout stopped the playback.
    :param play_s: seconds from the first message to the last image's status (or the drain
        timeout).
    :param node_cpu: the started node's CPU use over ``play_s`` (cores), ``None`` when unknown.
    """

    sent: List[FrameRecord] = field(default_factory=list)
    orig_stamp: Dict[int, int] = field(default_factory=dict)
    timed_out: bool = False
    play_s: float = 0.0
    node_cpu: Optional[float] = None


def _play_loop(player: _Player, bag: Path, contents: _BagContents, k: int, start: float,
               rate: float, deadline: float, playback: _Playback) -> None:
    """
    Play the bag once at its timing (times ``1 / rate``), restamping with the send time.

    :param player: publishes the messages.
    :param bag: the bag.
    :param contents: :func:`_read_bag` of it.
    :param k: the loop, from 0.
    :param start: monotonic time of this loop's first message.
    :param rate: playback speed.
    :param deadline: monotonic time to stop at (``playback.timed_out`` then).
    :param playback: receives the images' records and original stamps.
    """
    new_stamps: Dict[int, int] = {}
    n_image = 0
    names = contents.names
    with Reader(bag) as reader:
        for conn, t_bag, data in reader.messages(contents.connections):
            target = start + (t_bag - contents.start) * 1e-9 / rate
            if target > deadline:
                playback.timed_out = True
                return
            delay = target - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            if conn.msgtype in HEADER_FIRST:
                orig = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
                orig_ns = orig[0] * 1_000_000_000 + orig[1]
                stamp = new_stamps.setdefault(orig_ns, time.time_ns())
                data = _restamp(bytes(data), stamp)
                if conn.topic == contents.image_topic:
                    name = names[n_image] if n_image < len(names) else f'frame-{n_image}'
                    playback.sent.append(FrameRecord(name, k, stamp))
                    playback.orig_stamp[stamp] = orig_ns
                    n_image += 1
            player.publishers[conn.topic].publish(bytes(data))


def _play(player: _Player, proc: Optional[subprocess.Popen], bag: Path,
          contents: _BagContents, rate: float, loop: int, timeout: Optional[float],
          startup_timeout: float, drain_timeout: float) -> _Playback:
    """
    Wait for the node, play the bag ``loop`` times, wait for the last image's status.

    :param player: publishes the messages and records the answers.
    :param proc: the started node (``None``: attached to a running one).
    :param bag: the bag.
    :param contents: :func:`_read_bag` of it.
    :param rate: playback speed.
    :param loop: how many times to play it.
    :param timeout: stop playing after this many seconds (``None``: play everything).
    :param startup_timeout: seconds to wait for the node to subscribe.
    :param drain_timeout: seconds to wait for the last image's status.
    :return: what was sent, with the play time and the node's CPU use.
    """
    t0 = time.monotonic()
    topics = [c.topic for c in contents.connections]
    wait_topics = [t for t in (contents.image_topic, CAMERA_INFO_TOPIC) if t in topics]
    wait_until(lambda: player.matched(wait_topics), startup_timeout,
               'the localizer node to subscribe', proc)
    # discovery is per direction: give the node's side (its readers of our images, our
    # readers of its volatile status) time to match too, or the first messages are lost
    time.sleep(SETTLE_S)
    logger.info('node ready after %.1f s; playing %s (%d loop(s) at %gx)',
                time.monotonic() - t0, bag, loop, rate)
    deadline = math.inf if timeout is None else time.monotonic() + timeout
    n_images = next(c.msgcount for c in contents.connections
                    if c.topic == contents.image_topic)
    period_ns = contents.duration / max(n_images - 1, 1)     # gap between two loops
    playback = _Playback()
    play_start = time.monotonic()
    cpu_start = None if proc is None else process_cpu_s(proc.pid)
    for k in range(loop):
        loop_offset = k * (contents.duration + period_ns) / rate * 1e-9
        _play_loop(player, bag, contents, k, play_start + loop_offset, rate, deadline, playback)
        if playback.timed_out:
            break
    if playback.sent:
        last = playback.sent[-1].stamp_ns
        try:
            wait_until(lambda: last in player.recorder.status, drain_timeout,
                       'the status of the last frame', proc)
        except TimeoutError as e:
            logger.warning('%s', e)
    playback.play_s = time.monotonic() - play_start
    cpu_end = None if proc is None else process_cpu_s(proc.pid)
    if cpu_start is not None and cpu_end is not None and playback.play_s > 0:
        playback.node_cpu = (cpu_end - cpu_start) / playback.play_s
    return playback


def _replay_summary(playback: _Playback, recorder: Recorder, attach: bool,
                    node_rc: Optional[int]) -> Dict[str, Any]:
    """
    Summarize a scored playback: :func:`.node_eval.summarize` plus the node's numbers.

    :param playback: the scored playback.
    :param recorder: the node's answers.
    :param attach: the node was already running (its drop count did not start at 0).
    :param node_rc: the started node's exit status (``None``: attached).
    :return: the summary, without ``conf`` and ``frames``.
    """
    summary = summarize(playback.sent)
    counts = [m.frames_dropped for m, _ in recorder.status.values()]
    # the node's own count (its latest-only slot) vs images that never reached it; a node we
    # attached to may have dropped frames before this replay
    baseline = min(counts, default=0) if attach else 0
    summary['frames_dropped_by_node'] = max(counts, default=0) - baseline
    summary['node_exit_status'] = node_rc
    # sustained output rate and the node's CPU use (cores busy) while the bag played
    play_s = playback.play_s
    summary['play_s'] = play_s
    summary['poses_per_s'] = summary['successes'] / play_s if play_s > 0 else None
    summary['node_cpu_cores'] = playback.node_cpu
    summary['timed_out'] = playback.timed_out
    return summary


def replay_eval(bag: Path, map_path: Optional[Path] = None, rate: float = 1.0,
                out: Optional[Path] = None, plots: Optional[Path] = None, attach: bool = False,
                loop: int = 1, timeout: Optional[float] = None,
                node_params: Sequence[str] = (), startup_timeout: float = 300.0,
                drain_timeout: float = 60.0, pose_topic: str = POSE_TOPIC,
                status_topic: str = STATUS_TOPIC) -> Dict[str, Any]:
    """
    Play a bag through the localizer node and score its poses against the bag's ground truth.

    :param bag: bag written by :func:`from_dataset` (any bag with images, ``CameraInfo`` and
        ``PoseStamped`` ground truth on the standard topics works).
    :param map_path: map for the node this function starts; unused with ``attach``.
    :param rate: playback speed (1.0: the bag's timing).
    :param out: write the summary and per-frame records here as JSON.
    :param plots: write PNG plots into this directory.
    :param attach: use an already running node instead of starting one.
    :param loop: play the bag this many times.
    :param timeout: stop playing after this many seconds (``None``: play everything).
    :param node_params: extra ``name:=value`` parameters for the started node; with
        ``attach``, ``base_frame`` / ``base_from_camera`` here tell how the running node
        publishes (for scoring).
    :param startup_timeout: seconds to wait for the node to load its map and subscribe.
    :param drain_timeout: seconds to wait for results after the last message.
    :param pose_topic: the node's pose topic.
    :param status_topic: the node's status topic.
    :return: the summary (see :func:`.node_eval.summarize`) with ``frames`` and ``conf`` added.
    """
    if not attach and map_path is None:
        raise ValueError('replay-eval needs --map unless it attaches to a running node')
    if not rate > 0 or loop < 1:
        raise ValueError(f'rate must be positive and loop >= 1 (got {rate}, {loop})')
    use_shm_profile()
    params = param_values(node_params)
    T_base_cam = scoring_frame(params)
    contents = _read_bag(bag)
    node_params = list(node_params)
    if contents.image_topic == COMPRESSED_TOPIC and 'image_transport' not in params:
        node_params.append('image_transport:=compressed')
    player = _Player(contents.connections, pose_topic, status_topic)
    proc = None
    node_rc = None
    try:
        if not attach:
            cmd = node_command(Path(map_path), node_params)
            logger.info('starting the node: %s', ' '.join(cmd))
            proc = subprocess.Popen(cmd, env=ros_environment())
        playback = _play(player, proc, bag, contents, rate, loop, timeout, startup_timeout,
                         drain_timeout)
    finally:
        if proc is not None:
            node_rc = stop_node(proc)
        player.close()
    sent = playback.sent
    score(sent, contents.gt, playback.orig_stamp, player.recorder, T_base_cam)
    summary = _replay_summary(playback, player.recorder, attach, node_rc)
    summary['conf'] = {'bag': str(bag), 'map': None if map_path is None else str(map_path),
                       'rate': rate, 'loop': loop, 'attach': attach,
                       'node_params': list(node_params), 'image_topic': contents.image_topic,
                       'scored_frame': 'base' if T_base_cam is not None else 'camera'}
    summary['frames'] = [json_frame(r) for r in sent]
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
        logger.info('wrote %s', out)
    if plots is not None and sent:
        write_plots([asdict(r) for r in sent if r.T_cw_gt is not None], plots,
                    title=f"map {Path(map_path).name if map_path else '(attached node)'}, "
                    f'bag {Path(bag).name}')
    return summary


# --- CLI -------------------------------------------------------------------------------------
def build_parser() -> argparse.ArgumentParser:
    """Build the ``liteloc-bag`` argument parser."""
    parser = argparse.ArgumentParser(prog='liteloc-bag', description=__doc__.split('\n\n')[0])
    sub = parser.add_subparsers(dest='command', required=True)
    fd = sub.add_parser('from-dataset', help='write a dataset split as a rosbag2 bag')
    fd.add_argument('dataset', type=Path)
    fd.add_argument('out', type=Path)
    fd.add_argument('--storage', choices=sorted(STORAGES), default='mcap')
    fd.add_argument('--split', choices=('train', 'test'), default='test')
    fd.add_argument('--rate', type=float, default=1.0, help='frames per second (default 1)')
    fd.add_argument('--format', default='auto', choices=('auto',) + FORMATS,
                    help='dataset format (default: detect)')
    fd.add_argument('--limit', type=int, default=None, help='write at most N frames')
    fd.add_argument('--compressed', nargs='?', const='jpeg', default=None,
                    choices=COMPRESSED_CODECS,
                    help='write sensor_msgs/CompressedImage (jpeg unless png is given) on '
                    f'{COMPRESSED_TOPIC}')
    fd.add_argument('--jpeg-quality', type=int, default=95, help='JPEG quality (default 95)')
    re = sub.add_parser('replay-eval', help='replay a bag through the localizer and score it')
    re.add_argument('bag', type=Path)
    re.add_argument('--map', type=Path, default=None, help='map for the started node')
    re.add_argument('--rate', type=float, default=1.0, help='playback speed (default 1x)')
    re.add_argument('--out', type=Path, default=None, help='results JSON')
    re.add_argument('--plots', type=Path, default=None, help='directory for PNG plots')
    re.add_argument('--attach', action='store_true', help='use a running localizer node')
    re.add_argument('--loop', type=int, default=1, help='play the bag N times')
    re.add_argument('--timeout', type=float, default=None, help='stop playing after S seconds')
    re.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                    help='extra node parameter (repeatable)')
    re.add_argument('--startup-timeout', type=float, default=300.0,
                    help='seconds to wait for the node to subscribe')
    le = sub.add_parser('live-eval', help='stream a dataset live to the localizer (as a robot '
                        'does) and score it as Nav2 composes the robot pose')
    le.add_argument('dataset', type=Path)
    le.add_argument('--map', type=Path, default=None, help='map for the started node')
    le.add_argument('--config', choices=sorted(live.CONFIGS), default='nav2',
                    help='nav2: base_link, map -> odom, mount and odometry on TF; plain: the '
                    'camera pose only (default nav2)')
    le.add_argument('--rate', type=float, default=10.0, help='images per second (default 10)')
    le.add_argument('--stride', type=int, default=1, help='play every N-th frame')
    le.add_argument('--split', choices=('train', 'test'), default='test')
    le.add_argument('--limit', type=int, default=None, help='play at most N frames')
    le.add_argument('--duration', type=float, default=None,
                    help='stream S seconds, the frames forward and back (default: once)')
    le.add_argument('--odom-rate', type=float, default=50.0, help='odometry Hz (default 50)')
    le.add_argument('--drift', type=float, nargs=4, default=list(live.DEFAULT_DRIFT),
                    metavar=('VX', 'VY', 'VZ', 'YAW'),
                    help='odometry drift: m/s along the map axes and deg/s about map z '
                    f'(default {" ".join(map(str, live.DEFAULT_DRIFT))})')
    le.add_argument('--jpeg-quality', type=int, default=90, help='JPEG quality (default 90)')
    le.add_argument('--out', type=Path, default=None, help='results JSON')
    le.add_argument('--attach', action='store_true', help='use a running localizer node')
    le.add_argument('-p', '--param', action='append', default=[], metavar='NAME:=VALUE',
                    help='extra node parameter (repeatable)')
    le.add_argument('--startup-timeout', type=float, default=300.0,
                    help='seconds to wait for the node to subscribe')
    return parser


def main(argv: Optional[Sequence[str]] = None) -> int:
    """
    Run ``liteloc-bag``.

    :param argv: arguments after the program name (default ``sys.argv[1:]``).
    :return: exit status.
    """
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.INFO, format='[%(levelname)s] %(name)s: %(message)s')
    try:
        if args.command == 'from-dataset':
            from_dataset(args.dataset, args.out, args.storage, args.split, args.rate,
                         args.format, limit=args.limit, compressed=args.compressed,
                         jpeg_quality=args.jpeg_quality)
            return 0
        if args.command == 'live-eval':
            summary = live.live_eval(
                args.dataset, args.map, config=args.config, rate=args.rate,
                stride=args.stride, split=args.split, limit=args.limit,
                duration=args.duration, odom_rate=args.odom_rate, drift=tuple(args.drift),
                jpeg_quality=args.jpeg_quality, node_params=args.param, attach=args.attach,
                out=args.out, startup_timeout=args.startup_timeout)
            text = live.format_live_summary(summary)
        else:
            summary = replay_eval(args.bag, args.map, args.rate, args.out, args.plots,
                                  args.attach, args.loop, args.timeout, args.param,
                                  args.startup_timeout)
            text = format_summary(summary)
    except (OSError, ValueError, RuntimeError, ReaderError, WriterError) as e:
        logger.error('%s', e)
        return 1
    print(text)
    return 0 if summary['node_exit_status'] in (0, None) else 1


if __name__ == '__main__':
    raise SystemExit(main())
