# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""``liteloc-demo``: scene, map, bag and replay through the node process, end to end."""

import json
import os

from liteloc_ros.mapping import pipeline
from liteloc_ros.ros import demo
import pytest


def test_demo_confs_are_consistent():
    for name, conf in demo.CONFS.items():
        assert conf.n_train > 0 and conf.n_test > 0 and conf.rate > 0, name
        assert demo.map_conf(conf).name == pipeline.get_conf(conf.map_preset).name


@pytest.mark.slow
def test_demo_tiny_end_to_end(tmp_path, monkeypatch, capsys):
    monkeypatch.setenv('ROS_DOMAIN_ID', str(85 + os.getpid() % 5))
    monkeypatch.setenv('ROS_AUTOMATIC_DISCOVERY_RANGE', 'LOCALHOST')
    work = tmp_path / 'demo'
    assert demo.main(['--work-dir', str(work), '--size', 'tiny']) == 0
    out = capsys.readouterr().out
    assert 'median error' in out and 'latency' in out
    results = json.loads((work / 'results.json').read_text())
    conf = demo.CONFS['tiny']
    assert results['frames_sent'] == conf.n_test
    assert results['successes'] + results['frames_dropped'] + results['frames_failed'] == \
        conf.n_test
    assert results['successes'] >= conf.n_test // 2
    assert results['node_exit_status'] == 0
    assert (work / 'plots' / 'error_cdf.png').is_file()
    # a second run reuses the scene, map and bag
    mtime = (work / 'map.liteloc').stat().st_mtime
    assert demo.main(['--work-dir', str(work), '--size', 'tiny']) == 0
    assert (work / 'map.liteloc').stat().st_mtime == mtime


def test_demo_map_conf_applies_its_overrides():
    c = demo.CONFS['demo']
    mc = demo.map_conf(c)
    assert (mc.train.steps, mc.train.lr_features, mc.detector.steps) == \
        (c.map_steps, c.lr_features, c.detector_steps)
    tiny, fast = demo.map_conf(demo.CONFS['tiny']), pipeline.get_conf('fast')
    assert tiny.train.lr_features == fast.train.lr_features
    assert tiny.detector.steps == fast.detector.steps
