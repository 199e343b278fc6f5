# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The managed node and its services through real rclpy services, with scripted localizers.

Lifecycle transitions go through ``/localizer/change_state`` as a lifecycle manager sends
them; ``~/relocalize`` and ``~/load_map`` are called as clients would call them.
"""

import threading
import time

from diagnostic_msgs.msg import DiagnosticStatus
from lifecycle_msgs.srv import ChangeState, GetState
from liteloc_msgs.msg import LocalizationStatus
from liteloc_msgs.srv import LoadMap
from liteloc_ros.geometry import make_pose, so3_exp
from liteloc_ros.ros.convert import make_header, pose_to_msg
from liteloc_ros.ros.node import LocalizerNode
from liteloc_ros.ros.params import StartupError
from node_harness import CAM, DOMAINS, next_stamp, RGB, ScriptedLocalizer
import pytest
import rclpy
from rclpy.context import Context
from rclpy.parameter import Parameter
from rclpy.signals import SignalHandlerOptions
from std_srvs.srv import Trigger


class Factory:
    """``localizer_factory`` stand-in: paths name what happens (``bad``, ``slow``, else ok)."""

    def __init__(self) -> None:
        self.made = []

    def __call__(self, path, config):
        if 'missing' in path:
            raise StartupError(f"map file '{path}' does not exist or is not a file")
        if 'bad' in path:
            raise ValueError(f'{path}: not a LiteLoc map (bad magic)')
        if 'slow' in path:
            time.sleep(1.5)
        loc = ScriptedLocalizer(name=path)
        loc.config = config
        self.made.append(loc)
        return loc


def _transition(harness, label: str) -> bool:
    request = ChangeState.Request()
    request.transition.label = label
    return harness.call(ChangeState, '/localizer/change_state', request).success


def _state(harness) -> str:
    return harness.call(GetState, '/localizer/get_state', GetState.Request()).current_state.label


def test_lifecycle_through_services(scripted):
    """Unconfigured at start without autostart; configure fails, then succeeds; full cycle."""
    factory = Factory()
    harness, _, node = scripted(localizer=None, factory=factory, autostart=False,
                                diagnostics_period_s=0.1, map='/maps/missing.liteloc')
    assert _state(harness) == 'unconfigured'
    assert not _transition(harness, 'configure')
    assert _state(harness) == 'unconfigured'
    diag = harness.diagnostic(lambda s, v: 'configure failed' in s.message, 10.0)
    assert diag.level == DiagnosticStatus.ERROR and 'does not exist' in diag.message
    # the map stays writable while unconfigured: retry with another one
    assert node.set_parameters([Parameter('map', value='/maps/bad.liteloc')])[0].successful
    assert not _transition(harness, 'configure')
    assert 'not a LiteLoc map' in node._configure_error
    assert node.set_parameters([Parameter('map', value='/maps/good.liteloc')])[0].successful
    assert _transition(harness, 'configure') and _state(harness) == 'inactive'
    assert not node.set_parameters([Parameter('map', value='/maps/x.liteloc')])[0].successful
    assert not node.set_parameters([Parameter('image_topic', value='/x')])[0].successful
    assert harness.image_pub.get_subscription_count() == 0     # inactive: no subscriptions
    assert _transition(harness, 'activate') and _state(harness) == 'active'
    harness.wait_matched(10.0)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK
    assert factory.made[-1].calls
    # deactivate: subscriptions go, nothing is localized
    assert _transition(harness, 'deactivate') and _state(harness) == 'inactive'
    harness.wait_for(lambda: harness.image_pub.get_subscription_count() == 0, 10.0, 'unsub')
    calls = len(factory.made[-1].calls)
    harness.send(RGB, CAM, next_stamp())
    time.sleep(0.5)
    assert len(factory.made[-1].calls) == calls
    assert _transition(harness, 'cleanup') and _state(harness) == 'unconfigured'
    assert node.localizer is None                              # the map is freed
    assert node.set_parameters([Parameter('map', value='/maps/other.liteloc')])[0].successful
    assert _transition(harness, 'configure') and _transition(harness, 'activate')
    assert factory.made[-1].name == '/maps/other.liteloc'
    assert _transition(harness, 'shutdown') and _state(harness) == 'finalized'


@pytest.mark.parametrize('overrides, message', [
    ({'image_qos': 'fast'}, 'image_qos'),
    ({'base_frame': 'base_link', 'base_from_camera': [0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 0.5]},
     'not a rigid transform'),
    ({'base_frame': 'base_link', 'base_from_camera': [0.0, float('nan'), 0.0, 0.0, 0.0, 0.0,
                                                      1.0]}, 'NaN'),
    ({'base_frame': 'base_link', 'base_from_camera': [0.0, 0.0, 1.0]}, '7 values'),
    ({'publish_tf': True}, 'publish_tf needs base_frame'),
    ({'publish_tf': True, 'base_frame': 'odom'}, 'must differ'),
])
def test_invalid_parameters_are_a_startup_error(overrides, message):
    """With autostart a configure failure raises StartupError (main exits with status 1)."""
    ctx = Context()
    rclpy.init(context=ctx, domain_id=next(DOMAINS),
               signal_handler_options=SignalHandlerOptions.NO)
    try:
        with pytest.raises(StartupError, match=message):
            LocalizerNode(localizer=ScriptedLocalizer(), context=ctx,
                          parameter_overrides=[Parameter(k, value=v)
                                               for k, v in overrides.items()])
    finally:
        rclpy.try_shutdown(context=ctx)


def test_non_rigid_base_from_camera_keeps_a_managed_node_alive(scripted):
    """Without autostart the same error is a failed configure; fixing the value recovers."""
    harness, _, node = scripted(autostart=False, base_frame='base_link',
                                base_from_camera=[0.0, 0.0, 0.0, 0.1, 0.0, 0.0, 0.5])
    assert not _transition(harness, 'configure')
    assert 'not a rigid transform' in node._configure_error
    # not the identity, so camera_mount auto takes it rather than waiting for TF
    assert node.set_parameters([Parameter('base_from_camera',
                                          value=[0.0, 0.0, 0.1, 0.0, 0.0, 0.0, 1.0])])[0] \
        .successful
    assert _transition(harness, 'configure') and _transition(harness, 'activate')
    harness.wait_matched(10.0)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK


def test_relocalize_drops_the_prior(scripted):
    harness, loc, node = scripted(prior_timeout_s=100.0)
    prior = make_pose(so3_exp([0.0, 0.1, 0.0]), [0.1, 0.2, 0.3])
    stamp = next_stamp()
    harness.prior_pub.publish(pose_to_msg(prior, None, make_header(stamp, 'map')))
    time.sleep(0.2)
    harness.send(RGB, CAM, stamp + 1)
    harness.status_for(stamp + 1, 10.0)
    assert loc.calls[-1][2] is not None                      # the prior was handed over
    response = harness.call(Trigger, '/localizer/relocalize', Trigger.Request())
    assert response.success and 'sparse' in response.message
    harness.send(RGB, CAM, stamp + 2)
    harness.status_for(stamp + 2, 10.0)
    assert loc.calls[-1][2] is None                          # forgotten: the sparse stage runs


def test_load_map_swaps_between_frames_and_keeps_serving(scripted):
    """Failures keep the old map; a slow load answers late while frames keep coming back."""
    factory = Factory()
    first = ScriptedLocalizer(delay=0.05, name='first')
    harness, _, node = scripted(localizer=first, factory=factory)
    for path, why in (('/maps/missing.liteloc', 'does not exist'),
                      ('/maps/bad.liteloc', 'not a LiteLoc map'), ('', 'path is empty')):
        response = harness.call(LoadMap, '/localizer/load_map', LoadMap.Request(path=path))
        assert not response.success and why in response.message, response.message
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    assert harness.status_for(stamp, 10.0).status == LocalizationStatus.OK
    assert len(first.calls) == 1                             # still the first map

    client = harness.node.create_client(LoadMap, '/localizer/load_map')
    assert client.wait_for_service(timeout_sec=10.0)
    future = client.call_async(LoadMap.Request(path='/maps/slow.liteloc'))
    during = []
    t0 = time.monotonic()
    while not future.done() and time.monotonic() - t0 < 10.0:
        s = next_stamp()
        harness.send(RGB, CAM, s)
        harness.status_for(s, 5.0)
        during.append(s)
    harness.wait_for(future.done, 10.0, 'the load_map response')
    assert future.result().success and 'tracking reset' in future.result().message
    assert len(during) >= 2                                  # image handling never blocked
    assert node.get_parameter('map').value == '/maps/slow.liteloc'
    new = factory.made[-1]
    calls, new_calls = len(first.calls), len(new.calls)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    harness.status_for(stamp, 10.0)
    assert len(first.calls) == calls and len(new.calls) == new_calls + 1
    assert new.calls[0][2] is None                           # tracking reset: no prior


def test_load_map_waits_for_the_frame_in_progress(scripted):
    """The swap never happens in the middle of a localize call."""
    factory = Factory()
    slow = ScriptedLocalizer(delay=1.0, name='slow-frame')
    harness, _, node = scripted(localizer=slow, factory=factory)
    stamp = next_stamp()
    harness.send(RGB, CAM, stamp)
    harness.wait_for(lambda: slow.calls, 5.0, 'the frame to start')
    done = threading.Event()
    response = []

    def call():
        response.append(harness.call(LoadMap, '/localizer/load_map',
                                     LoadMap.Request(path='/maps/quick.liteloc')))
        done.set()
    threading.Thread(target=call, daemon=True).start()
    status = harness.status_for(stamp, 10.0)
    assert status.status == LocalizationStatus.OK           # finished on the old map
    assert done.wait(10.0) and response[0].success
    assert node.localizer is factory.made[-1]
