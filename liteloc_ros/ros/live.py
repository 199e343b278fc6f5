# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
``liteloc-bag live-eval``: a live client that streams to the localizer as a robot does.

It scores the node's output as Nav2 composes the robot pose.

:func:`live_eval` starts the ``localizer`` node as its own process (as ``replay-eval`` does,
or attaches to a running one), waits until it subscribes, and then plays a dataset split in
real time from an rclpy node in its own context: at ``rate`` Hz a JPEG
``sensor_msgs/CompressedImage`` on ``/camera/image_raw/compressed`` and its ``CameraInfo``,
stamped with the wall-clock send time, ``frame_id`` :data:`OPTICAL_FRAME`.

Configurations (:data:`CONFIGS`):

- ``nav2``: the node publishes ``base_link`` and ``map -> odom`` and takes the camera mount
  from TF. The client publishes the mount on ``/tf_static`` in two hops (``base_link ->
  camera_link``, :data:`MOUNT_XYZ` / :data:`MOUNT_RPY_DEG`; ``camera_link ->
  camera_optical_frame``, the REP 103 optical rotation) and a drifting odometry
  ``odom -> base_link`` on ``/tf`` at ``odom_rate`` Hz (:class:`DriftingOdometry`). At every
  odometry tick while the images play, once the node's first ``map -> odom`` has arrived,
  it composes the latest one with ``odom -> base_link`` as Nav2 does and scores the result
  against the ground-truth base pose at that tick. ``nav2_pose`` in the summary holds
  ``p50_cm``, ``p95_cm``, ``max_cm``, ``p50_deg``, ``p95_deg`` of those errors, ``ticks``
  scored, ``odom_ticks_published``, ``map_odom_received``, ``first_fix_s`` (first image
  sent to first ``map -> odom`` received), and for comparison on the same ticks
  ``odom_only_p95_cm`` / ``_deg`` (odometry alone, as if ``map == odom``: the drift) and
  ``first_fix_held_p95_cm`` (the first ``map -> odom`` kept for the whole run).
- ``plain``: only compressed images; the node publishes the camera pose and no TF.

Both record per image what ``replay-eval`` records (status, pose, latency, per-stage times)
and score the published pose (the camera's, or ``base_link``'s with ``nav2``) against the
ground truth.

Transforms are 4x4 matrices named ``T_<to>_<from>`` (:mod:`.transforms`): ``T_map_base`` is
the base's pose in the map. Times are wall-clock nanoseconds (``time.time_ns``).
"""

from dataclasses import dataclass, field
import json
import logging
import math
import os
from pathlib import Path
import subprocess
import threading
import time
from typing import Any, Dict, List, Optional, Sequence, Tuple

from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
import numpy as np
import rclpy
from rclpy.context import Context
from rclpy.executors import SingleThreadedExecutor
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy
from rclpy.signals import SignalHandlerOptions
from scipy.spatial.transform import Rotation
from sensor_msgs.msg import CameraInfo, CompressedImage
from tf2_msgs.msg import TFMessage
from tqdm import tqdm

from .convert import camera_to_info, make_header, rgb_to_compressed, TIME_FIELDS
from .environment import ros_environment, use_shm_profile
from .node_eval import (CAMERA_INFO_TOPIC, COMPRESSED_TOPIC, format_summary, FrameRecord,
                        json_frame, node_command, param_values, POSE_TOPIC, process_cpu_s,
                        Recorder, score, scoring_frame, SETTLE_S, STATUS_TOPIC, stop_node,
                        summarize, wait_until)
from .transforms import strip_frame, transform_stamped, transform_to_matrix
from ..datasets import load_dataset, read_image
from ..geometry import interpolate_pose, invert_pose, make_pose, rotation_angle_deg, so3_exp

logger = logging.getLogger(__name__)

TF_TOPIC = '/tf'
TF_STATIC_TOPIC = '/tf_static'
MAP_FRAME = 'map'
ODOM_FRAME = 'odom'
BASE_FRAME = 'base_link'
CAMERA_LINK = 'camera_link'
OPTICAL_FRAME = 'camera_optical_frame'
#: Node parameters of each configuration (``node_params`` are appended after them).
CONFIGS: Dict[str, Tuple[str, ...]] = {
    'nav2': (f'base_frame:={BASE_FRAME}', 'publish_tf:=true', 'image_transport:=compressed',
             'camera_mount:=tf', f'odom_frame:={ODOM_FRAME}'),
    'plain': ('image_transport:=compressed',),
}
#: ``base_link -> camera_link``: translation (m) and fixed-axis roll, pitch, yaw (deg).
MOUNT_XYZ = (0.1, 0.0, 0.3)
MOUNT_RPY_DEG = (1.0, 5.0, -2.0)
#: REP 103 ``camera_link`` (x forward, y left, z up) -> optical (x right, y down, z forward):
#: the columns are the optical axes in ``camera_link``.
OPTICAL_ROTATION = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])
#: Odometry drift ``(vx, vy, vz, yaw_rate)``: m/s along the map axes and deg/s about map z.
DEFAULT_DRIFT = (0.02, 0.0, 0.0, 1.0)
DRAIN_TIMEOUT_S = 30.0


def camera_mount(xyz: Sequence[float] = MOUNT_XYZ,
                 rpy_deg: Sequence[float] = MOUNT_RPY_DEG) -> Tuple[np.ndarray, np.ndarray]:
    """
    Build the two hops of the camera mount that the ``nav2`` configuration publishes.

    :param xyz: ``camera_link`` origin in ``base_link`` (m).
    :param rpy_deg: ``camera_link``'s fixed-axis roll, pitch, yaw in ``base_link`` (deg).
    :return: ``(T_base_link, T_link_optical)``; their product is ``T_base_cam``
        (``base_from_camera``).
    """
    R = Rotation.from_euler('xyz', rpy_deg, degrees=True).as_matrix()
    return make_pose(R, xyz), make_pose(OPTICAL_ROTATION, np.zeros(3))


def pose_gap(T_a: np.ndarray, T_b: np.ndarray) -> Tuple[float, float]:
    """
    Distance between two poses of a frame in the same parent (``T_map_base`` style).

    :param T_a: 4x4 pose.
    :param T_b: 4x4 pose.
    :return: ``(position cm, rotation deg)``.
    """
    cm = float(np.linalg.norm(T_a[:3, 3] - T_b[:3, 3])) * 100.0
    return cm, rotation_angle_deg(T_a[:3, :3] @ T_b[:3, :3].T)


class DriftingOdometry:
    """
    Ground-truth base trajectory of the played frames, and odometry that drifts from it.

    The base pose at time ``t`` lies between frames ``k`` and ``k + 1`` whose send times
    bracket ``t`` (linear in translation, slerp in rotation); before the first and after the
    last frame the base stands still. The odometry frame drifts away from the map while the
    frames play: ``T_map_odom(t)`` rotates about map z at the yaw rate and moves at the
    velocity, from identity at the first frame, so ``T_odom_base = T_map_odom^-1 T_map_base``.

    :param times_ns: send time of each played frame ``[N]``, increasing.
    :param T_map_base: ground-truth base pose of each played frame ``[N, 4, 4]``.
    :param drift: ``(vx, vy, vz, yaw_rate)``: m/s and deg/s.
    """

    def __init__(self, times_ns: Sequence[int], T_map_base: Sequence[np.ndarray],
                 drift: Sequence[float] = DEFAULT_DRIFT) -> None:
        self.times = np.asarray(times_ns, dtype=np.int64)
        self.poses = np.asarray(T_map_base, dtype=np.float64).reshape(-1, 4, 4)
        if len(self.times) == 0 or len(self.times) != len(self.poses):
            raise ValueError(f'need one pose per time, got {len(self.times)} times and '
                             f'{len(self.poses)} poses')
        if np.any(np.diff(self.times) <= 0):
            raise ValueError('frame times must increase')
        if len(drift) != 4:
            raise ValueError(f'drift is (vx, vy, vz, yaw_deg_s), got {list(drift)}')
        self.velocity = np.asarray(drift[:3], dtype=np.float64)
        self.yaw_rate = math.radians(float(drift[3]))

    def base_in_map(self, t_ns: int) -> np.ndarray:
        """Ground-truth ``T_map_base`` at ``t_ns``."""
        k = int(np.searchsorted(self.times, t_ns, side='right')) - 1
        if k < 0:
            return self.poses[0].copy()
        if k >= len(self.times) - 1:
            return self.poses[-1].copy()
        s = (t_ns - self.times[k]) / float(self.times[k + 1] - self.times[k])
        return interpolate_pose(self.poses[k], self.poses[k + 1], s)

    def map_from_odom(self, t_ns: int) -> np.ndarray:
        """Drift ``T_map_odom`` at ``t_ns`` (identity until the first frame)."""
        t = min(max(int(t_ns), int(self.times[0])), int(self.times[-1]))
        dt = (t - int(self.times[0])) * 1e-9
        return make_pose(so3_exp([0.0, 0.0, self.yaw_rate * dt]), self.velocity * dt)

    def odom_from_base(self, t_ns: int) -> np.ndarray:
        """Odometry ``T_odom_base`` at ``t_ns``."""
        return invert_pose(self.map_from_odom(t_ns)) @ self.base_in_map(t_ns)


def schedule(n_frames: int, count: int) -> List[Tuple[int, int]]:
    """
    Frames to play, forward and back so that the trajectory never jumps.

    :param n_frames: frames selected.
    :param count: images to send.
    :return: ``(frame index, pass)`` per image; a pass ends where the direction turns.
    """
    if n_frames < 1 or count < 0:
        raise ValueError(f'need frames and a non-negative count, got {n_frames}, {count}')
    if n_frames == 1:
        return [(0, k) for k in range(count)]
    span = n_frames - 1
    out = []
    for k in range(count):
        p = k % (2 * span)
        out.append((p if p <= span else 2 * span - p, max(k - 1, 0) // span))
    return out


@dataclass
class _Item:
    """One selected frame, encoded once."""

    name: str
    image: CompressedImage
    info: CameraInfo
    T_cw: np.ndarray


def _load_items(dataset: Path, split: str, stride: int, limit: Optional[int],
                jpeg_quality: int) -> List[_Item]:
    if stride < 1:
        raise ValueError(f'stride must be >= 1, got {stride}')
    frames = load_dataset(dataset).split(split)[::stride][:limit]
    if not frames:
        raise ValueError(f"dataset {dataset} has no '{split}' frames")
    header = make_header(0, OPTICAL_FRAME)
    items = []
    for frame in tqdm(frames, desc='encoding', unit='frame'):
        rgb = read_image(frame.image_path)
        if (rgb.shape[1], rgb.shape[0]) != frame.camera.size:
            raise ValueError(f'{frame.image_path}: image is {rgb.shape[1]}x{rgb.shape[0]}, '
                             f'camera says {frame.camera.width}x{frame.camera.height}')
        items.append(_Item(frame.name, rgb_to_compressed(rgb, header, 'jpeg', jpeg_quality),
                           camera_to_info(frame.camera, header), frame.T_cw))
    return items


class _LiveClient:
    """The robot's side: an rclpy node in its own context, spun by its own thread."""

    def __init__(self, nav2: bool) -> None:
        self.context = Context()
        rclpy.init(context=self.context, signal_handler_options=SignalHandlerOptions.NO)
        self.node = node = rclpy.create_node('liteloc_live_client', context=self.context)
        self.recorder = Recorder()
        self.nav2 = nav2
        self.image_pub = node.create_publisher(CompressedImage, COMPRESSED_TOPIC, 10)
        self.info_pub = node.create_publisher(CameraInfo, CAMERA_INFO_TOPIC, 10)
        latched = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE,
                             durability=DurabilityPolicy.TRANSIENT_LOCAL)
        node.create_subscription(LocalizationStatus, STATUS_TOPIC,
                                 self.recorder.on_status, QoSProfile(depth=100))
        node.create_subscription(PoseWithCovarianceStamped, POSE_TOPIC,
                                 self.recorder.on_pose, latched)
        self.lock = threading.Lock()
        self.map_odom: Optional[np.ndarray] = None
        self.first_map_odom: Optional[Tuple[int, np.ndarray]] = None    # (receipt ns, T)
        self.map_odom_count = 0
        if nav2:
            self.tf_pub = node.create_publisher(TFMessage, TF_TOPIC, QoSProfile(depth=100))
            self.tf_static_pub = node.create_publisher(
                TFMessage, TF_STATIC_TOPIC,
                QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE,
                           durability=DurabilityPolicy.TRANSIENT_LOCAL))
            node.create_subscription(TFMessage, TF_TOPIC, self._on_tf, QoSProfile(depth=100))
        self.executor = SingleThreadedExecutor(context=self.context)
        self.executor.add_node(node)
        self.thread = threading.Thread(target=self.executor.spin, name='liteloc-live-client',
                                       daemon=True)
        self.thread.start()

    def _on_tf(self, msg: TFMessage) -> None:
        """Keep the latest ``map -> odom`` (our own ``odom -> base_link`` comes back too)."""
        for t in msg.transforms:
            if (strip_frame(t.header.frame_id), strip_frame(t.child_frame_id)) != \
                    (MAP_FRAME, ODOM_FRAME):
                continue
            try:
                T = transform_to_matrix(t.transform)
            except ValueError as e:
                logger.warning('map -> odom rejected: %s', e)
                continue
            with self.lock:
                self.map_odom = T
                self.map_odom_count += 1
                if self.first_map_odom is None:
                    self.first_map_odom = (time.time_ns(), T)

    def latest_map_odom(self) -> Tuple[Optional[np.ndarray], Optional[np.ndarray]]:
        """``(latest, first)`` ``map -> odom`` received (``None`` before the first)."""
        with self.lock:
            first = None if self.first_map_odom is None else self.first_map_odom[1]
            return self.map_odom, first

    def matched(self) -> bool:
        """Whether the node subscribes to the images and publishes what we record."""
        n = self.node
        ok = (self.image_pub.get_subscription_count() > 0
              and self.info_pub.get_subscription_count() > 0
              and n.count_publishers(STATUS_TOPIC) > 0
              and n.count_publishers(POSE_TOPIC) > 0)
        # our own /tf publisher and subscription count as well: the node adds one of each
        return ok and (not self.nav2 or (n.count_publishers(TF_TOPIC) > 1
                                         and n.count_subscribers(TF_STATIC_TOPIC) > 0))

    def publish_mount(self, T_base_link: np.ndarray, T_link_optical: np.ndarray) -> None:
        """Publish the two static hops of the camera mount on ``/tf_static``."""
        stamp = time.time_ns()
        self.tf_static_pub.publish(TFMessage(transforms=[
            transform_stamped(T_base_link, make_header(stamp, BASE_FRAME), CAMERA_LINK),
            transform_stamped(T_link_optical, make_header(stamp, CAMERA_LINK), OPTICAL_FRAME)]))

    def close(self) -> None:
        """Stop spinning and shut the context down (executor first, then the node)."""
        self.executor.shutdown()
        self.thread.join()
        self.node.destroy_node()
        rclpy.try_shutdown(context=self.context)


class _OdometryStreamer(threading.Thread):
    """
    Publishes ``odom -> base_link`` at a fixed rate and scores the Nav2 pose at each tick.

    Sleeps until the next tick (ticks missed while late are skipped, never burst). A tick
    inside ``window`` (the play, first to last image) after the first ``map -> odom`` is
    scored: ``(nav2 cm, nav2 deg, odom cm, odom deg, first-fix-held cm)``.
    """

    def __init__(self, client: _LiveClient, odometry: DriftingOdometry, rate: float,
                 window: Tuple[int, int]) -> None:
        super().__init__(name='liteloc-live-odometry', daemon=True)
        self.client, self.odometry, self.period, self.window = client, odometry, 1 / rate, window
        self.halt = threading.Event()
        self.published = 0
        self.errors: List[Tuple[float, float, float, float, float]] = []

    def run(self) -> None:
        """Tick until :attr:`halt` is set."""
        next_t = time.monotonic()
        while not self.halt.wait(max(0.0, next_t - time.monotonic())):
            self._tick(time.time_ns())
            next_t += self.period
            late = time.monotonic() - next_t
            if late > 0:
                next_t += math.ceil(late / self.period) * self.period

    def _tick(self, stamp: int) -> None:
        T_odom_base = self.odometry.odom_from_base(stamp)
        self.client.tf_pub.publish(TFMessage(transforms=[
            transform_stamped(T_odom_base, make_header(stamp, ODOM_FRAME), BASE_FRAME)]))
        self.published += 1
        T_map_odom, first = self.client.latest_map_odom()
        if T_map_odom is None or not self.window[0] <= stamp <= self.window[1]:
            return
        T_gt = self.odometry.base_in_map(stamp)
        self.errors.append(pose_gap(T_map_odom @ T_odom_base, T_gt)
                           + pose_gap(T_odom_base, T_gt)
                           + pose_gap(first @ T_odom_base, T_gt)[:1])


@dataclass
class _Session:
    """What one live run collected, before scoring."""

    sent: List[FrameRecord] = field(default_factory=list)
    index: Dict[int, int] = field(default_factory=dict)     # image stamp -> item index
    play_s: float = 0.0
    node_cpu: Optional[float] = None
    client_cpu: Optional[float] = None
    node_rc: Optional[int] = None
    odometry: Optional[_OdometryStreamer] = None
    first_map_odom_ns: Optional[int] = None
    map_odom_count: int = 0


def _play(client: _LiveClient, items: List[_Item], plan: List[Tuple[int, int]],
          start: float, period: float, session: _Session,
          proc: Optional[subprocess.Popen]) -> None:
    """Send the planned images at ``start + k * period`` (monotonic), stamped now."""
    for k, (i, loop) in enumerate(plan):
        delay = start + k * period - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        if proc is not None and proc.poll() is not None:
            logger.error('the localizer node exited with status %s after %d images; '
                         'stopping', proc.returncode, k)
            return
        stamp = time.time_ns()
        header = make_header(stamp, OPTICAL_FRAME)
        item = items[i]
        item.info.header, item.image.header = header, header
        client.info_pub.publish(item.info)
        client.image_pub.publish(item.image)
        session.sent.append(FrameRecord(item.name, loop, stamp))
        session.index[stamp] = i


def _stream(client: _LiveClient, items: List[_Item], plan: List[Tuple[int, int]],
            rate: float, odom: Optional[Tuple[float, Sequence[float], np.ndarray]],
            proc: Optional[subprocess.Popen], startup_timeout: float,
            drain_timeout: float) -> _Session:
    """Wait for the node, pre-roll the odometry, play, drain; the node's CPU over the play."""
    t0 = time.monotonic()
    wait_until(client.matched, startup_timeout, 'the localizer node to subscribe', proc)
    session = _Session()
    period = 1.0 / rate
    # the settle time (discovery of the node's side) doubles as the odometry's pre-roll
    start_mono = time.monotonic() + SETTLE_S
    start_ns = time.time_ns() + int(SETTLE_S * 1e9)
    logger.info('node ready after %.1f s; streaming %d images at %g Hz', time.monotonic() - t0,
                len(plan), rate)
    if odom is not None:
        odom_rate, drift, T_base_cam = odom
        # knots at the scheduled send times; the images' stamps lag them by the sleep's jitter
        times = [start_ns + int(round(k * period * 1e9)) for k in range(len(plan))]
        poses = [invert_pose(items[i].T_cw) @ invert_pose(T_base_cam) for i, _ in plan]
        session.odometry = _OdometryStreamer(client, DriftingOdometry(times, poses, drift),
                                             odom_rate, (times[0], times[-1]))
        session.odometry.start()
    try:
        cpu_start = None if proc is None else process_cpu_s(proc.pid)
        own_start = process_cpu_s(os.getpid())
        _play(client, items, plan, start_mono, period, session, proc)
        if session.sent:
            last = session.sent[-1].stamp_ns
            try:
                wait_until(lambda: last in client.recorder.status, drain_timeout,
                           'the status of the last image', proc)
            except (TimeoutError, RuntimeError) as e:
                logger.warning('%s', e)
        session.play_s = time.monotonic() - start_mono
        cpu_end = None if proc is None else process_cpu_s(proc.pid)
        own_end = process_cpu_s(os.getpid())
        if session.play_s > 0:
            if cpu_start is not None and cpu_end is not None:
                session.node_cpu = (cpu_end - cpu_start) / session.play_s
            if own_start is not None and own_end is not None:
                session.client_cpu = (own_end - own_start) / session.play_s
    finally:
        if session.odometry is not None:
            session.odometry.halt.set()
            session.odometry.join()
    with client.lock:
        session.map_odom_count = client.map_odom_count
        if client.first_map_odom is not None:
            session.first_map_odom_ns = client.first_map_odom[0]
    return session


def _percentile(values: np.ndarray, q: float) -> Optional[float]:
    return float(np.percentile(values, q)) if values.size else None


def _nav2_summary(session: _Session) -> Dict[str, Any]:
    """``nav2_pose``: the composed robot pose at the odometry ticks, and odometry alone."""
    e = np.asarray(session.odometry.errors, dtype=np.float64).reshape(-1, 5)
    first = session.sent[0].stamp_ns if session.sent else None
    fix = session.first_map_odom_ns
    return {
        'p50_cm': _percentile(e[:, 0], 50), 'p95_cm': _percentile(e[:, 0], 95),
        'max_cm': float(e[:, 0].max()) if len(e) else None,
        'p50_deg': _percentile(e[:, 1], 50), 'p95_deg': _percentile(e[:, 1], 95),
        'ticks': int(len(e)), 'odom_ticks_published': session.odometry.published,
        'map_odom_received': session.map_odom_count,
        'first_fix_s': None if fix is None or first is None else (fix - first) * 1e-9,
        'odom_only_p95_cm': _percentile(e[:, 2], 95),
        'odom_only_p95_deg': _percentile(e[:, 3], 95),
        'first_fix_held_p95_cm': _percentile(e[:, 4], 95),
    }


def _stage_times(processed: List[FrameRecord]) -> Dict[str, Dict[str, float]]:
    """Median and maximum of each stage time over the frames the localizer ran on."""
    out = {}
    for key in TIME_FIELDS:
        v = np.array([r.times.get(key, 0.0) for r in processed], dtype=np.float64)
        if v.size:
            out[key] = {'median': float(np.median(v)), 'max': float(v.max())}
    return out


def longest_gap_s(records: Sequence[Any]) -> Optional[float]:
    """
    Return the longest stream time without a pose: between two posed images, or from the first.

    :param records: the sent images' records (``stamp_ns``, ``success``), in stream order
    :return: seconds; None without records
    """
    if not records:
        return None
    posed = [records[0].stamp_ns] + [r.stamp_ns for r in records if r.success]
    if not records[-1].success:
        posed.append(records[-1].stamp_ns)
    return float(np.max(np.diff(posed), initial=0)) * 1e-9


def _summarize(session: _Session, items: List[_Item], client: _LiveClient,
               T_base_cam: Optional[np.ndarray], attach: bool) -> Dict[str, Any]:
    """Score the images (``replay-eval``'s records and summary) and add the live numbers."""
    sent = session.sent
    gt = {i: item.T_cw for i, item in enumerate(items)}
    score(sent, gt, session.index, client.recorder, T_base_cam)
    summary = summarize(sent)
    with client.recorder.lock:
        counts = [m.frames_dropped for m, _ in client.recorder.status.values()]
        pose_times = [t for s, (_, t) in client.recorder.pose.items() if s in session.index]
    baseline = min(counts, default=0) if attach else 0
    processed = [r for r in sent if r.status in ('OK', 'LOST')]
    first = sent[0].stamp_ns if sent else None
    summary.update(
        poses=summary['successes'],
        answered=sum(r.status != 'DROPPED' or r.success for r in sent),
        processed=len(processed),
        frames_dropped_by_node=max(counts, default=0) - baseline,
        tracked_fraction=(sum(r.mode == 'tracking' for r in processed) / len(processed)
                          if processed else None),
        first_pose_s=(min(pose_times) - first) * 1e-9 if pose_times and first else None,
        longest_gap_s=longest_gap_s(sent),
        stage_times=_stage_times(processed),
        play_s=session.play_s,
        poses_per_s=summary['successes'] / session.play_s if session.play_s > 0 else None,
        node_cpu_cores=session.node_cpu,
        client_cpu_cores=session.client_cpu,
        node_exit_status=session.node_rc,
        nav2_pose=None if session.odometry is None else _nav2_summary(session))
    return summary


def _check_arguments(config: str, map_path: Optional[Path], attach: bool, rate: float,
                     odom_rate: float, duration: Optional[float]) -> None:
    if config not in CONFIGS:
        raise ValueError(f"unknown config '{config}', expected one of {', '.join(CONFIGS)}")
    if not attach and map_path is None:
        raise ValueError('live-eval needs a map unless it attaches to a running node')
    if not rate > 0 or not odom_rate > 0 or (duration is not None and not duration > 0):
        raise ValueError(f'rate, odom_rate and duration must be positive (got {rate}, '
                         f'{odom_rate}, {duration})')


def live_eval(dataset: Path, map_path: Optional[Path] = None, *, config: str = 'nav2',
              rate: float = 10.0, stride: int = 1, split: str = 'test',
              limit: Optional[int] = None, duration: Optional[float] = None,
              odom_rate: float = 50.0, drift: Sequence[float] = DEFAULT_DRIFT,
              jpeg_quality: int = 90, node_params: Sequence[str] = (), attach: bool = False,
              out: Optional[Path] = None, startup_timeout: float = 300.0,
              drain_timeout: float = DRAIN_TIMEOUT_S) -> Dict[str, Any]:
    """
    Stream a dataset split live to the localizer node and score it (see the module docstring).

    :param dataset: dataset root (any layout ``load_dataset`` reads).
    :param map_path: map for the node this function starts; unused with ``attach``.
    :param config: ``'nav2'`` or ``'plain'`` (:data:`CONFIGS`).
    :param rate: images per second.
    :param stride: play every ``stride``-th frame of the split.
    :param split: ``'train'`` or ``'test'``.
    :param limit: play at most this many frames (after ``stride``).
    :param duration: stream for this many seconds, playing the frames forward and back
        (``None``: the frames once).
    :param odom_rate: ``odom -> base_link`` rate, Hz (``nav2``).
    :param drift: odometry drift ``(vx, vy, vz, yaw_rate)`` in m/s and deg/s (``nav2``).
    :param jpeg_quality: JPEG quality, 1-100.
    :param node_params: extra ``name:=value`` parameters for the started node, after the
        configuration's; with ``attach`` they tell how the running node publishes (``plain``).
    :param attach: use an already running node instead of starting one.
    :param out: write the summary with the per-image records here as JSON.
    :param startup_timeout: seconds to wait for the node to load its map and subscribe.
    :param drain_timeout: seconds to wait for the last image's status after it was sent.
    :return: :func:`.node_eval.summarize` of the images plus ``poses``,
        ``answered``, ``processed``, ``frames_dropped_by_node``, ``tracked_fraction``,
        ``first_pose_s``, ``stage_times`` (``{stage: {median, max}}``, seconds),
        ``play_s``, ``poses_per_s``, ``node_cpu_cores``, ``client_cpu_cores`` (this process,
        the client, over the play), ``node_exit_status``, ``nav2_pose``
        (``nav2``, else ``None``), ``conf`` and ``frames``.
    """
    _check_arguments(config, map_path, attach, rate, odom_rate, duration)
    nav2 = config == 'nav2'
    params = list(CONFIGS[config]) + list(node_params)
    mount = camera_mount()
    T_base_cam = mount[0] @ mount[1] if nav2 else scoring_frame(param_values(params))
    items = _load_items(Path(dataset), split, stride, limit, jpeg_quality)
    plan = schedule(len(items), len(items) if duration is None
                    else max(1, int(round(duration * rate))))
    use_shm_profile()
    client, proc = _LiveClient(nav2), None
    try:
        if nav2:
            client.publish_mount(*mount)
        if not attach:
            cmd = node_command(Path(map_path), params)
            logger.info('starting the node: %s', ' '.join(cmd))
            proc = subprocess.Popen(cmd, env=ros_environment())
        session = _stream(client, items, plan, rate,
                          (odom_rate, drift, T_base_cam) if nav2 else None, proc,
                          startup_timeout, drain_timeout)
    finally:
        rc = None if proc is None else stop_node(proc)
        client.close()
    session.node_rc = rc
    summary = _summarize(session, items, client, T_base_cam, attach)
    summary['conf'] = {
        'dataset': str(dataset), 'map': None if map_path is None else str(map_path),
        'config': config, 'rate': rate, 'stride': stride, 'split': split, 'limit': limit,
        'duration': duration, 'odom_rate': odom_rate, 'drift': list(drift),
        'jpeg_quality': jpeg_quality, 'node_params': params, 'attach': attach,
        'frames_selected': len(items), 'image_topic': COMPRESSED_TOPIC,
        'scored_frame': 'base' if T_base_cam is not None else 'camera',
        'mount': {'xyz': list(MOUNT_XYZ), 'rpy_deg': list(MOUNT_RPY_DEG)} if nav2 else None}
    summary['frames'] = [json_frame(r) for r in session.sent]
    if out is not None:
        Path(out).parent.mkdir(parents=True, exist_ok=True)
        Path(out).write_text(json.dumps(summary, indent=1))
        logger.info('wrote %s', out)
    return summary


def format_live_summary(summary: Dict[str, Any]) -> str:
    """Format a :func:`live_eval` summary: ``replay-eval``'s lines plus the Nav2 pose."""
    def num(value: Optional[float], fmt: str = '.2f') -> str:
        return 'n/a' if value is None else format(value, fmt)
    lines = [format_summary(summary),
             f"answered {summary['answered']} of {summary['frames_sent']} images, tracked "
             f"{num(summary['tracked_fraction'])} of those processed, first pose after "
             f"{num(summary['first_pose_s'])} s"]
    nav = summary.get('nav2_pose')
    if nav:
        lines.append(f"Nav2 pose over {nav['ticks']} odometry ticks: p50 {num(nav['p50_cm'])} "
                     f"cm, p95 {num(nav['p95_cm'])} cm / {num(nav['p95_deg'])} deg, max "
                     f"{num(nav['max_cm'])} cm; odometry alone p95 "
                     f"{num(nav['odom_only_p95_cm'])} cm; first fix after "
                     f"{num(nav['first_fix_s'])} s")
    return '\n'.join(lines)
