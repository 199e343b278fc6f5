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
import os
from pathlib import Path
import signal
import struct
import subprocess
import sys
import threading
import time
from typing import Any, Dict, Iterable, List, Optional, Sequence, Tuple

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
                      pose_stamped, rgb_to_compressed, rgb_to_image, stamp_to_ns, TIME_FIELDS)
from .environment import ros_environment, use_shm_profile
from .params import IDENTITY_POSE, rigid_from_xyz_quat, StartupError
from .transforms import base_pose
from ..datasets import FORMATS, load_dataset, read_image
from ..geometry import invert_pose, pose_error
from ..localization.covariance import pose_error_vector
from ..localization.evaluate import (format_covariance_report, summarize as eval_summarize,
                                     write_plots)

logger = logging.getLogger(__name__)

IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = IMAGE_TOPIC + '/compressed'
CAMERA_INFO_TOPIC = '/camera/camera_info'
GROUND_TRUTH_TOPIC = '/liteloc/ground_truth'
POSE_TOPIC = '/liteloc/pose'
STATUS_TOPIC = '/liteloc/status'
FRAMES_KEY = 'liteloc.frames'
SETTLE_S = 1.0
STORAGES = {'mcap': StoragePlugin.MCAP, 'sqlite3': StoragePlugin.SQLITE3}
#: Message types whose serialized form starts with a ``std_msgs/Header`` (stamp at byte 4).
HEADER_FIRST = {'sensor_msgs/msg/Image', 'sensor_msgs/msg/CameraInfo',
                'sensor_msgs/msg/CompressedImage', 'geometry_msgs/msg/PoseStamped',
                'geometry_msgs/msg/PoseWithCovarianceStamped'}
STATUS_NAMES = {LocalizationStatus.OK: 'OK', LocalizationStatus.LOST: 'LOST',
                LocalizationStatus.NO_CAMERA_INFO: 'NO_CAMERA_INFO',
                LocalizationStatus.BAD_INPUT: 'BAD_INPUT', LocalizationStatus.NO_MAP: 'NO_MAP',
                LocalizationStatus.WAITING_FOR_TRANSFORM: 'WAITING_FOR_TRANSFORM'}
MODE_NAMES = {LocalizationStatus.MODE_SINGLE_SHOT: 'single_shot',
              LocalizationStatus.MODE_TRACKING: 'tracking'}
SOURCE_NAMES = {LocalizationStatus.SOURCE_NONE: 'none', LocalizationStatus.SOURCE_SPARSE: 'sparse',
                LocalizationStatus.SOURCE_DENSE: 'dense', LocalizationStatus.SOURCE_PRIOR: 'prior'}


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
@dataclass
class FrameRecord:
    """
    What happened to one image sent by the player.

    :param name: dataset frame name (or ``frame-<index>``).
    :param loop: playback loop, from 0.
    :param stamp_ns: stamp the player wrote (its wall-clock send time).
    :param status: ``OK``, ``LOST``, ``BAD_INPUT``, ... or ``DROPPED`` (no status came back).
    :param reason: the node's reason for a failure.
    :param source: pose source (``sparse``, ``dense``, ``prior``, ``none``).
    :param t_err_cm: camera-centre error, ``inf`` without a pose.
    :param r_err_deg: rotation error, ``inf`` without a pose.
    :param latency_s: image stamp to receipt of the pose (of the status when no pose).
    :param node_latency_s: latency the node reported in the status.
    :param time_total_s: the localizer's own total time.
    :param success: a pose came back (``liteloc-eval``'s record field).
    :param times: the localizer's per-stage times from the status (``liteloc-eval``'s keys).
    :param dense_iterations: dense iterations the node reported (``None``: no status came).
    :param mode: ``single_shot`` or ``tracking``, as the node reported it (``None``: no status).
    :param T_cw: the estimated pose (world -> published frame: the camera, or the base with
        ``base_frame``), as a nested list (``None`` without one).
    :param T_cw_gt: the ground-truth pose of the same frame, as a nested list.
    :param error6: 6-D error (``covariance.pose_error_vector``), ``None`` without a pose.
    :param covariance: the published 6x6 covariance, ``None`` without a pose.
    :param use: where the node's time went on the frame (``LocalizationStatus``' profile
        fields: ``queue_wait``, ``cpu_time``, ``process_cpu_time``, ``voluntary_switches``,
        ``involuntary_switches``, ``page_faults``, ``gc_collections``, ``gc_time``), empty
        without a status.
    :param slowest_stage: the status' ``slowest_stage`` (``stall: ...`` for a stall).
    """

    name: str
    loop: int
    stamp_ns: int
    status: str = 'DROPPED'
    reason: str = ''
    source: str = 'none'
    t_err_cm: float = math.inf
    r_err_deg: float = math.inf
    latency_s: float = math.nan
    node_latency_s: float = math.nan
    time_total_s: float = math.nan
    success: bool = False
    times: Dict[str, float] = field(default_factory=dict)
    dense_iterations: Optional[int] = None
    mode: Optional[str] = None
    T_cw: Optional[List[List[float]]] = None
    T_cw_gt: Optional[List[List[float]]] = None
    error6: Optional[List[float]] = None
    covariance: Optional[List[List[float]]] = None
    use: Dict[str, float] = field(default_factory=dict)
    slowest_stage: str = ''


#: ``LocalizationStatus`` fields saying where a frame's time went (:class:`FrameRecord`.use).
PROFILE_FIELDS = ('queue_wait', 'cpu_time', 'process_cpu_time', 'voluntary_switches',
                  'involuntary_switches', 'page_faults', 'gc_collections', 'gc_time')


@dataclass
class _Recorder:
    status: Dict[int, Tuple[LocalizationStatus, int]] = field(default_factory=dict)
    pose: Dict[int, Tuple[PoseWithCovarianceStamped, int]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_status(self, msg: LocalizationStatus) -> None:
        with self.lock:
            self.status[stamp_to_ns(msg.header.stamp)] = (msg, time.time_ns())

    def on_pose(self, msg: PoseWithCovarianceStamped) -> None:
        with self.lock:
            self.pose[stamp_to_ns(msg.header.stamp)] = (msg, time.time_ns())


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


def _node_command(map_path: Path, params: Sequence[str]) -> List[str]:
    cmd = [sys.executable, '-m', 'liteloc_ros.ros.node', '--ros-args', '-p', f'map:={map_path}']
    for p in params:
        cmd += ['-p', p]
    return cmd


class _Player:
    """An rclpy node in its own context that publishes raw bag messages and records results."""

    def __init__(self, connections: Iterable[Any], pose_topic: str, status_topic: str) -> None:
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = rclpy.create_node('liteloc_player', context=self.context)
        self.recorder = _Recorder()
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


def _wait(predicate, timeout: float, what: str, proc: Optional[subprocess.Popen] = None,
          poll: float = 0.05) -> None:
    deadline = time.monotonic() + timeout
    while not predicate():
        if proc is not None and proc.poll() is not None:
            raise RuntimeError(f'the localizer node exited with status {proc.returncode} '
                               f'while waiting for {what}')
        if time.monotonic() > deadline:
            raise TimeoutError(f'timed out after {timeout:.0f} s waiting for {what}')
        time.sleep(poll)


def process_cpu_s(pid: int) -> Optional[float]:
    """
    CPU time (user + system, seconds) a process has used so far, from ``/proc/<pid>/stat``.

    :param pid: process id.
    :return: seconds, or None where ``/proc`` cannot be read (not Linux, process gone).
    """
    try:
        fields = Path(f'/proc/{pid}/stat').read_text().rsplit(')', 1)[1].split()
    except (OSError, IndexError):
        return None
    # after the command name: state is field 3, utime and stime are fields 14 and 15
    return (int(fields[11]) + int(fields[12])) / os.sysconf('SC_CLK_TCK')


def stop_node(proc: subprocess.Popen, timeout: float = 60.0) -> int:
    """
    Stop a node process with SIGINT (then SIGKILL if it hangs).

    :return: its exit status.
    """
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout)
        except subprocess.TimeoutExpired:
            logger.error('localizer did not stop within %.0f s of SIGINT; killing it', timeout)
            proc.kill()
            proc.wait()
    return proc.returncode


def _score(sent: List[FrameRecord], gt: Dict[int, np.ndarray],
           orig_stamp: Dict[int, int], recorder: _Recorder,
           T_base_cam: Optional[np.ndarray] = None) -> None:
    with recorder.lock:
        statuses, poses = dict(recorder.status), dict(recorder.pose)
    for rec in sent:
        if rec.stamp_ns in statuses:
            msg, t_status = statuses[rec.stamp_ns]
            rec.status = STATUS_NAMES.get(msg.status, str(msg.status))
            rec.reason, rec.source = msg.reason, SOURCE_NAMES.get(msg.pose_source, 'none')
            rec.node_latency_s, rec.time_total_s = float(msg.latency), float(msg.time_total)
            rec.latency_s = (t_status - rec.stamp_ns) * 1e-9
            rec.times = {key: float(getattr(msg, f)) for key, f in TIME_FIELDS.items()}
            rec.dense_iterations = int(msg.dense_iterations)
            rec.mode = MODE_NAMES.get(msg.mode)
            rec.use = {f: float(getattr(msg, f)) for f in PROFILE_FIELDS}
            rec.slowest_stage = msg.slowest_stage
        T_gt = gt.get(orig_stamp[rec.stamp_ns])
        if T_gt is not None and T_base_cam is not None:      # ground truth of the base
            T_gt = invert_pose(base_pose(invert_pose(T_gt), T_base_cam))
        rec.T_cw_gt = None if T_gt is None else T_gt.tolist()
        if rec.stamp_ns in poses and T_gt is not None:
            msg, t_pose = poses[rec.stamp_ns]
            T_cw = pose_from_msg(msg)
            rec.latency_s = (t_pose - rec.stamp_ns) * 1e-9
            rec.success, rec.T_cw = True, T_cw.tolist()
            rec.t_err_cm, rec.r_err_deg = pose_error(T_cw, T_gt)
            rec.error6 = pose_error_vector(T_cw, T_gt).tolist()
            rec.covariance = np.reshape(msg.pose.covariance, (6, 6)).tolist()


def summarize(records: List[FrameRecord]) -> Dict[str, Any]:
    """
    Accuracy and latency of a replay: ``liteloc-eval``'s summary plus the online numbers.

    Every image sent is a query; one without a pose (failed, rejected or dropped) counts with
    infinite errors, as in ``liteloc-eval``.

    :param records: one per image sent.
    :return: :func:`liteloc_ros.localization.evaluate.summarize` of the records, plus frame counts
        (sent, dropped, failed, per status), latency median / p95 (image stamp to receipt)
        and ``stalls``: the frames whose stage took over 3x its running median, with what it
        did, and the node's collections and queue waits over the frames.
    """
    out = eval_summarize([asdict(r) for r in records])
    lat = np.array([r.latency_s for r in records if math.isfinite(r.latency_s)])
    used = [r for r in records if r.use]
    out['stalls'] = {
        'count': sum(r.slowest_stage.startswith('stall:') for r in records),
        'frames': [{'name': r.name, 'what': r.slowest_stage} for r in records
                   if r.slowest_stage.startswith('stall:')],
        'gc_collections': int(sum(r.use['gc_collections'] for r in used)),
        'gc_s': float(sum(r.use['gc_time'] for r in used)),
        'queue_wait_p95_s': float(np.percentile([r.use['queue_wait'] for r in used], 95))
        if used else None}
    out.update(
        frames_sent=len(records),
        frames_dropped=sum(r.status == 'DROPPED' for r in records),
        frames_failed=sum(r.status not in ('OK', 'DROPPED') for r in records),
        latency_median_s=float(np.median(lat)) if lat.size else None,
        latency_p95_s=float(np.percentile(lat, 95)) if lat.size else None,
        status_counts={s: sum(r.status == s for r in records)
                       for s in sorted({r.status for r in records})})
    return out


def _json_frame(rec: FrameRecord) -> Dict[str, Any]:
    out = asdict(rec)
    for key, value in out.items():
        if isinstance(value, float) and not math.isfinite(value):
            out[key] = None
    return out


def _param_values(params: Sequence[str]) -> Dict[str, Any]:
    """``name:=value`` strings -> values, YAML-typed as ``--ros-args -p`` types them."""
    out = {}
    for p in params:
        name, sep, value = p.partition(':=')
        if not sep:
            raise ValueError(f"node parameter '{p}' is not name:=value")
        out[name.strip()] = yaml.safe_load(value)
    return out


def _scoring_frame(params: Dict[str, Any]) -> Optional[np.ndarray]:
    """``base_from_camera`` when ``base_frame`` is set (the frame the node publishes)."""
    if not str(params.get('base_frame', '') or '').strip():
        return None
    try:
        return rigid_from_xyz_quat(params.get('base_from_camera', IDENTITY_POSE))
    except StartupError as e:
        raise ValueError(str(e)) from e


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
    :return: the summary (see :func:`summarize`) with ``frames`` and ``conf`` added.
    """
    if not attach and map_path is None:
        raise ValueError('replay-eval needs --map unless it attaches to a running node')
    if not rate > 0 or loop < 1:
        raise ValueError(f'rate must be positive and loop >= 1 (got {rate}, {loop})')
    use_shm_profile()
    params = _param_values(node_params)
    T_base_cam = _scoring_frame(params)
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
    node_params = list(node_params)
    if image_topic == COMPRESSED_TOPIC and 'image_transport' not in params:
        node_params.append('image_transport:=compressed')
    player = _Player(connections, pose_topic, status_topic)
    proc = None
    sent: List[FrameRecord] = []
    orig_stamp: Dict[int, int] = {}
    node_rc = None
    timed_out = False
    play_s, node_cpu = 0.0, None
    try:
        if not attach:
            cmd = _node_command(Path(map_path), node_params)
            logger.info('starting the node: %s', ' '.join(cmd))
            proc = subprocess.Popen(cmd, env=ros_environment())
        t0 = time.monotonic()
        wait_topics = [t for t in (image_topic, CAMERA_INFO_TOPIC) if t in topics]
        _wait(lambda: player.matched(wait_topics), startup_timeout,
              'the localizer node to subscribe', proc)
        # discovery is per direction: give the node's side (its readers of our images, our
        # readers of its volatile status) time to match too, or the first messages are lost
        time.sleep(SETTLE_S)
        logger.info('node ready after %.1f s; playing %s (%d loop(s) at %gx)',
                    time.monotonic() - t0, bag, loop, rate)
        deadline = math.inf if timeout is None else time.monotonic() + timeout
        n_images = next(c.msgcount for c in connections if c.topic == image_topic)
        period_ns = bag_duration / max(n_images - 1, 1)     # gap between two loops
        play_start = time.monotonic()
        cpu_start = None if proc is None else process_cpu_s(proc.pid)
        for k in range(loop):
            loop_offset = k * (bag_duration + period_ns) / rate * 1e-9
            new_stamps: Dict[int, int] = {}
            n_image = 0
            with Reader(bag) as reader:
                for conn, t_bag, data in reader.messages(connections):
                    target = play_start + loop_offset + (t_bag - bag_start) * 1e-9 / rate
                    if target > deadline:
                        timed_out = True
                        break
                    delay = target - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                    if conn.msgtype in HEADER_FIRST:
                        orig = struct.unpack_from('<iI' if data[1] == 1 else '>iI', data, 4)
                        orig_ns = orig[0] * 1_000_000_000 + orig[1]
                        stamp = new_stamps.setdefault(orig_ns, time.time_ns())
                        data = _restamp(bytes(data), stamp)
                        if conn.topic == image_topic:
                            name = names[n_image] if n_image < len(names) else f'frame-{n_image}'
                            sent.append(FrameRecord(name, k, stamp))
                            orig_stamp[stamp] = orig_ns
                            n_image += 1
                    player.publishers[conn.topic].publish(bytes(data))
            if timed_out:
                break
        if sent:
            last = sent[-1].stamp_ns
            try:
                _wait(lambda: last in player.recorder.status, drain_timeout,
                      'the status of the last frame', proc)
            except TimeoutError as e:
                logger.warning('%s', e)
        play_s = time.monotonic() - play_start
        cpu_end = None if proc is None else process_cpu_s(proc.pid)
        if cpu_start is not None and cpu_end is not None and play_s > 0:
            node_cpu = (cpu_end - cpu_start) / play_s
    finally:
        if proc is not None:
            node_rc = stop_node(proc)
        player.close()
    _score(sent, gt, orig_stamp, player.recorder, T_base_cam)
    summary = summarize(sent)
    counts = [m.frames_dropped for m, _ in player.recorder.status.values()]
    # the node's own count (its latest-only slot) vs images that never reached it; a node we
    # attached to may have dropped frames before this replay
    baseline = min(counts, default=0) if attach else 0
    summary['frames_dropped_by_node'] = max(counts, default=0) - baseline
    summary['node_exit_status'] = node_rc
    # sustained output rate and the node's CPU use (cores busy) while the bag played
    summary['play_s'] = play_s
    summary['poses_per_s'] = summary['successes'] / play_s if play_s > 0 else None
    summary['node_cpu_cores'] = node_cpu
    summary['timed_out'] = timed_out
    summary['conf'] = {'bag': str(bag), 'map': None if map_path is None else str(map_path),
                       'rate': rate, 'loop': loop, 'attach': attach,
                       'node_params': list(node_params), 'image_topic': image_topic,
                       'scored_frame': 'base' if T_base_cam is not None else 'camera'}
    summary['frames'] = [_json_frame(r) for r in sent]
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
        logger.info('wrote %s', out)
    if plots is not None and sent:
        write_plots([asdict(r) for r in sent if r.T_cw_gt is not None], plots,
                    title=f"map {Path(map_path).name if map_path else '(attached node)'}, "
                    f'bag {Path(bag).name}')
    return summary


def format_summary(summary: Dict[str, Any]) -> str:
    """Format a :func:`replay_eval` summary as a few human-readable lines."""
    def num(value: Optional[float], scale: float = 1.0, fmt: str = '.2f') -> str:
        return 'n/a' if value is None else format(value * scale, fmt)
    recalls = ', '.join(f'{k} {100 * v:.1f} %' for k, v in summary['recall'].items())
    cov = summary.get('covariance')
    return (f"frames sent {summary['frames_sent']}, localized {summary['successes']}, "
            f"dropped {summary['frames_dropped']} (by the node's latest-only slot: "
            f"{summary['frames_dropped_by_node']}), failed {summary['frames_failed']}\n"
            f"median error {num(summary['median_t_cm'])} cm / "
            f"{num(summary['median_r_deg'])} deg; recall {recalls}\n"
            f"latency (image stamp to pose) median {num(summary['latency_median_s'], 1e3, '.0f')}"
            f" ms, p95 {num(summary['latency_p95_s'], 1e3, '.0f')} ms\n"
            f"{num(summary.get('poses_per_s'))} poses per second over "
            f"{num(summary.get('play_s'), 1.0, '.1f')} s, node CPU "
            f"{num(summary.get('node_cpu_cores'))} cores"
            + (f'\ncovariance: {format_covariance_report(cov)}' if cov else ''))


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
