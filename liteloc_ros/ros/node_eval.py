# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Evaluating a running ``localizer`` node over its topics: records, scoring and the process.

``replay-eval`` (:mod:`.bag`) and ``live-eval`` (:mod:`.live`) both send images to the node,
record what comes back on ``/liteloc/status`` and ``/liteloc/pose`` (:class:`Recorder`) and
score it per image (:class:`FrameRecord`, :func:`score`, :func:`summarize`). The node runs as
its own process (:func:`node_command`, :func:`wait_until`, :func:`stop_node`), its CPU use read
from ``/proc`` (:func:`process_cpu_s`). :mod:`.live` needs nothing else of :mod:`.bag`, whose
command line runs it, so the two do not import each other.
"""

from dataclasses import asdict, dataclass, field
import logging
import math
import os
from pathlib import Path
import signal
import subprocess
import sys
import threading
import time
from typing import Any, Callable, Dict, List, Optional, Sequence, Tuple

from geometry_msgs.msg import PoseWithCovarianceStamped
from liteloc_msgs.msg import LocalizationStatus
import numpy as np
import yaml

from .convert import pose_from_msg, stamp_to_ns, TIME_FIELDS
from .params import IDENTITY_POSE, rigid_from_xyz_quat, StartupError
from .transforms import base_pose
from ..geometry import invert_pose, pose_error
from ..localization.covariance import pose_error_vector
from ..localization.evaluate import format_covariance_report, summarize as eval_summarize

logger = logging.getLogger(__name__)

IMAGE_TOPIC = '/camera/image_raw'
COMPRESSED_TOPIC = IMAGE_TOPIC + '/compressed'
CAMERA_INFO_TOPIC = '/camera/camera_info'
POSE_TOPIC = '/liteloc/pose'
STATUS_TOPIC = '/liteloc/status'
#: Seconds to let discovery match the node's side after it subscribes.
SETTLE_S = 1.0
STATUS_NAMES = {LocalizationStatus.OK: 'OK', LocalizationStatus.LOST: 'LOST',
                LocalizationStatus.NO_CAMERA_INFO: 'NO_CAMERA_INFO',
                LocalizationStatus.BAD_INPUT: 'BAD_INPUT', LocalizationStatus.NO_MAP: 'NO_MAP',
                LocalizationStatus.WAITING_FOR_TRANSFORM: 'WAITING_FOR_TRANSFORM'}
MODE_NAMES = {LocalizationStatus.MODE_SINGLE_SHOT: 'single_shot',
              LocalizationStatus.MODE_TRACKING: 'tracking'}
SOURCE_NAMES = {LocalizationStatus.SOURCE_NONE: 'none', LocalizationStatus.SOURCE_SPARSE: 'sparse',
                LocalizationStatus.SOURCE_DENSE: 'dense', LocalizationStatus.SOURCE_PRIOR: 'prior'}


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
class Recorder:
    """
    The node's answers, keyed by the stamp of the image they answer.

    Filled from the subscription callbacks (an executor thread) and read by the scorer, so
    every access holds :attr:`lock`.

    :param status: image stamp (ns) -> ``(LocalizationStatus, receipt time ns)``.
    :param pose: image stamp (ns) -> ``(PoseWithCovarianceStamped, receipt time ns)``.
    :param lock: guards both dicts.
    """

    status: Dict[int, Tuple[LocalizationStatus, int]] = field(default_factory=dict)
    pose: Dict[int, Tuple[PoseWithCovarianceStamped, int]] = field(default_factory=dict)
    lock: threading.Lock = field(default_factory=threading.Lock)

    def on_status(self, msg: LocalizationStatus) -> None:
        """Keep a status with its receipt time (a later one for the same image replaces it)."""
        with self.lock:
            self.status[stamp_to_ns(msg.header.stamp)] = (msg, time.time_ns())

    def on_pose(self, msg: PoseWithCovarianceStamped) -> None:
        """Keep a pose with its receipt time (a later one for the same image replaces it)."""
        with self.lock:
            self.pose[stamp_to_ns(msg.header.stamp)] = (msg, time.time_ns())


def node_command(map_path: Path, params: Sequence[str]) -> List[str]:
    """
    Build the command line that starts the ``localizer`` node with this interpreter.

    :param map_path: the map the node loads.
    :param params: extra ``name:=value`` parameters, passed as ``-p`` in this order.
    :return: the argument list for :class:`subprocess.Popen`.
    """
    cmd = [sys.executable, '-m', 'liteloc_ros.ros.node', '--ros-args', '-p', f'map:={map_path}']
    for p in params:
        cmd += ['-p', p]
    return cmd


def wait_until(predicate: Callable[[], bool], timeout: float, what: str,
               proc: Optional[subprocess.Popen] = None, poll: float = 0.05) -> None:
    """
    Poll ``predicate`` until it holds; fail early when the node process has exited.

    :param predicate: the condition, called every ``poll`` seconds.
    :param timeout: seconds to wait at most.
    :param what: what is awaited, for the error messages.
    :param proc: the node process to watch (``None``: an attached node).
    :param poll: seconds between two calls of ``predicate``.
    :raises RuntimeError: when ``proc`` exits first.
    :raises TimeoutError: when ``timeout`` passes first.
    """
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


def score(sent: List[FrameRecord], gt: Dict[int, np.ndarray],
          orig_stamp: Dict[int, int], recorder: Recorder,
          T_base_cam: Optional[np.ndarray] = None) -> None:
    """
    Fill each record in place from the node's answers and score its pose.

    :param sent: the records of the images sent, by their send stamps.
    :param gt: key -> ground-truth ``T_cw`` (camera), for the keys of ``orig_stamp``.
    :param orig_stamp: send stamp -> key of the image's ground truth in ``gt``.
    :param recorder: what the node published.
    :param T_base_cam: ``base_from_camera`` when the node publishes the base: the ground truth
        is moved to the base the same way (``None``: the camera pose is scored).
    """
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


def json_frame(rec: FrameRecord) -> Dict[str, Any]:
    """Return a record as a JSON-ready dict: non-finite floats become ``None`` (``null``)."""
    out = asdict(rec)
    for key, value in out.items():
        if isinstance(value, float) and not math.isfinite(value):
            out[key] = None
    return out


def param_values(params: Sequence[str]) -> Dict[str, Any]:
    """``name:=value`` strings -> values, YAML-typed as ``--ros-args -p`` types them."""
    out = {}
    for p in params:
        name, sep, value = p.partition(':=')
        if not sep:
            raise ValueError(f"node parameter '{p}' is not name:=value")
        out[name.strip()] = yaml.safe_load(value)
    return out


def scoring_frame(params: Dict[str, Any]) -> Optional[np.ndarray]:
    """``base_from_camera`` when ``base_frame`` is set (the frame the node publishes)."""
    if not str(params.get('base_frame', '') or '').strip():
        return None
    try:
        return rigid_from_xyz_quat(params.get('base_from_camera', IDENTITY_POSE))
    except StartupError as e:
        raise ValueError(str(e)) from e


def format_summary(summary: Dict[str, Any]) -> str:
    """Format a ``replay-eval`` summary (:func:`.bag.replay_eval`) as human-readable lines."""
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
