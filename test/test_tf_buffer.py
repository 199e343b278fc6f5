# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""``liteloc_ros.tf_buffer``: chains of several hops checked against hand-composed matrices."""

import threading

from liteloc_ros.geometry import (interpolate_pose, invert_pose, make_pose, rotation_angle_deg,
                                  so3_exp, so3_log)
from liteloc_ros.tf_buffer import TfBuffer, TransformError
import numpy as np
import pytest

RNG = np.random.default_rng(11)
S = 1_000_000_000  # one second in ns


def _random_pose(scale: float = 1.0) -> np.ndarray:
    return make_pose(so3_exp(RNG.normal(size=3) * scale), RNG.normal(size=3))


def _robot_tree():
    """Map -> odom -> base_link (dynamic, two samples each), base -> camera (two static hops)."""
    buf = TfBuffer()
    edges = {
        'map_odom': (_random_pose(), _random_pose()),
        'odom_base': (_random_pose(), _random_pose()),
    }
    T_base_link = _random_pose()
    T_link_optical = _random_pose()
    buf.add('map', 'odom', 10 * S, edges['map_odom'][0])
    buf.add('/map', 'odom', 12 * S, edges['map_odom'][1])          # leading slash stripped
    buf.add('odom', 'base_link', 11 * S, edges['odom_base'][0])
    buf.add('odom', 'base_link', 13 * S, edges['odom_base'][1])
    buf.add('base_link', 'camera_link', 0, T_base_link, static=True)
    buf.add('camera_link', 'camera_optical_frame', 0, T_link_optical, static=True)
    return buf, edges, T_base_link, T_link_optical


def test_so3_log_inverts_so3_exp():
    for w in (RNG.normal(size=3), [0.0, 0.0, 1e-12], [np.pi - 1e-9, 0.0, 0.0]):
        R = so3_exp(w)
        assert rotation_angle_deg(so3_exp(so3_log(R)) @ R.T) < 1e-6


def test_lookup_composes_a_five_frame_chain_interpolated_per_edge():
    buf, edges, T_bl, T_lo = _robot_tree()
    t = 11_500_000_000
    T_map_odom = interpolate_pose(*edges['map_odom'], 0.75)        # 10 s .. 12 s
    T_odom_base = interpolate_pose(*edges['odom_base'], 0.25)      # 11 s .. 13 s
    expected = T_map_odom @ T_odom_base @ T_bl @ T_lo
    got = buf.lookup('map', 'camera_optical_frame', t)
    np.testing.assert_allclose(got, expected, atol=1e-12)
    np.testing.assert_allclose(buf.lookup('camera_optical_frame', 'map', t),
                               invert_pose(expected), atol=1e-12)
    # a chain through the common ancestor 'base_link' only needs the static hops
    np.testing.assert_allclose(buf.lookup('camera_link', 'camera_optical_frame', 0), T_lo,
                               atol=1e-12)
    np.testing.assert_allclose(buf.lookup('odom', 'odom', t), np.eye(4))
    assert buf.chain('map', 'camera_optical_frame') == [
        'map', 'odom', 'base_link', 'camera_link', 'camera_optical_frame']
    assert buf.frames() == {'map', 'odom', 'base_link', 'camera_link', 'camera_optical_frame'}


def test_lookup_between_siblings_goes_through_the_common_ancestor():
    buf = TfBuffer()
    T_a, T_b = _random_pose(), _random_pose()
    buf.add('base_link', 'left', 0, T_a, static=True)
    buf.add('base_link', 'right', 0, T_b, static=True)
    np.testing.assert_allclose(buf.lookup('left', 'right', 5), invert_pose(T_a) @ T_b,
                               atol=1e-12)
    assert buf.chain('left', 'right') == ['left', 'base_link', 'right']


def test_interpolation_is_linear_in_translation_and_slerp_in_rotation():
    buf = TfBuffer()
    T0 = make_pose(so3_exp([0.0, 0.0, 0.2]), [0.0, 0.0, 0.0])
    T1 = make_pose(so3_exp([0.0, 0.0, 0.6]), [1.0, 2.0, 0.0])
    buf.add('odom', 'base_link', 0, T0)
    buf.add('odom', 'base_link', 2 * S, T1)
    mid = buf.lookup('odom', 'base_link', S // 2)
    np.testing.assert_allclose(mid[:3, 3], [0.25, 0.5, 0.0], atol=1e-12)
    np.testing.assert_allclose(mid[:3, :3], so3_exp([0.0, 0.0, 0.3]), atol=1e-12)
    np.testing.assert_allclose(buf.lookup('odom', 'base_link', 2 * S), T1)   # exact sample


def test_samples_added_out_of_order_are_sorted_and_a_repeated_stamp_replaces():
    buf = TfBuffer()
    T0, T1, T2 = _random_pose(), _random_pose(), _random_pose()
    buf.add('odom', 'base', 2 * S, T1)
    buf.add('odom', 'base', 0, T0)
    buf.add('odom', 'base', 2 * S, T2)
    np.testing.assert_allclose(buf.lookup('odom', 'base', S), interpolate_pose(T0, T2, 0.5),
                               atol=1e-12)


def test_out_of_range_stamp_names_the_edge_and_the_stamp():
    buf, edges, _, _ = _robot_tree()
    with pytest.raises(TransformError, match=r"'odom' -> 'base_link'.*14\.000000000 s"):
        buf.lookup('map', 'camera_optical_frame', 14 * S)           # odom->base ends at 13 s
    with pytest.raises(TransformError, match=r"'odom' -> 'base_link'.*10\.500000000 s.*"
                                             r'span 11\.000000000 s to 13\.000000000 s'):
        buf.lookup('map', 'camera_optical_frame', 10_500_000_000)   # odom->base starts at 11
    with pytest.raises(TransformError, match=r"'map' -> 'odom'.*9\.500000000 s"):
        buf.lookup('map', 'odom', 9_500_000_000)                    # map->odom starts at 10
    assert not buf.can_transform('map', 'camera_optical_frame', 14 * S)
    assert buf.can_transform('map', 'camera_optical_frame', 12 * S)
    # within tolerance the nearest sample is held, never extrapolated
    got = buf.lookup('odom', 'base_link', 13 * S + S // 10, tolerance_ns=S // 5)
    np.testing.assert_allclose(got, edges['odom_base'][1])
    assert buf.can_transform('map', 'camera_optical_frame', 12 * S + 1, tolerance_ns=1)


def test_missing_edge_and_unknown_frame_are_named():
    buf = TfBuffer()
    buf.add('odom', 'base_link', 0, np.eye(4))
    buf.add('base_link', 'camera_link', 0, np.eye(4), static=True)
    buf.add('map', 'floor', 0, np.eye(4), static=True)
    with pytest.raises(TransformError, match=r"chain up from 'camera_link' ends at 'odom'.*"
                                             r"from 'map' ends at 'map'"):
        buf.lookup('map', 'camera_link', 0)
    with pytest.raises(TransformError, match=r"frame 'camera_optical_frame' is not in the TF"):
        buf.lookup('map', 'camera_optical_frame', 0)
    with pytest.raises(TransformError, match='not in the TF tree'):
        TfBuffer().lookup('map', 'odom', 0)
    assert not buf.can_transform('map', 'camera_link', 0)


def test_add_rejects_bad_edges():
    buf = TfBuffer()
    buf.add('odom', 'base_link', 0, np.eye(4))
    with pytest.raises(ValueError, match="already has parent 'odom'"):
        buf.add('map', 'base_link', 0, np.eye(4))
    with pytest.raises(ValueError, match='is dynamic already'):
        buf.add('odom', 'base_link', 0, np.eye(4), static=True)
    with pytest.raises(ValueError, match='to itself'):
        buf.add('a', '/a', 0, np.eye(4))
    with pytest.raises(ValueError, match='not rigid'):
        buf.add('a', 'b', 0, np.diag([2.0, 1.0, 1.0, 1.0]))
    with pytest.raises(ValueError, match='finite 4x4'):
        buf.add('a', 'b', 0, np.full((4, 4), np.nan))
    with pytest.raises(ValueError, match='max_age_s'):
        TfBuffer(max_age_s=0.0)


def test_max_age_drops_old_samples_per_edge():
    buf = TfBuffer(max_age_s=1.0)
    for k in range(5):
        buf.add('odom', 'base_link', k * S, make_pose(np.eye(3), [k, 0.0, 0.0]))
    assert not buf.can_transform('odom', 'base_link', S // 2)
    np.testing.assert_allclose(buf.lookup('odom', 'base_link', 3 * S + S // 2)[0, 3], 3.5)


def test_concurrent_adds_and_lookups():
    buf = TfBuffer(max_age_s=0.5)
    buf.add('base_link', 'camera', 0, _random_pose(), static=True)
    buf.add('odom', 'base_link', 0, np.eye(4))
    errors = []

    def writer():
        for k in range(1, 2000):
            buf.add('odom', 'base_link', k * 1_000_000, make_pose(np.eye(3), [k, 0.0, 0.0]))

    def reader():
        for _ in range(2000):
            try:
                buf.lookup('odom', 'camera', 0, tolerance_ns=10 * S)
            except TransformError as e:  # pragma: no cover - would be a race
                errors.append(e)

    threads = [threading.Thread(target=writer), threading.Thread(target=reader)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
