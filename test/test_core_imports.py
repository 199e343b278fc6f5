# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The core stays ROS-free: only ``liteloc_ros/ros/`` imports rclpy or ROS message packages.

A ROS message package is one that rosidl generates (``*_msgs``, ``*_srvs``, ``*_interfaces``
such as ``rcl_interfaces`` and ``builtin_interfaces``, or any package with a loaded ``msg`` /
``srv`` / ``action`` submodule). Modules are discovered from the source tree (so modules added
later are covered) and imported one after another in a fresh interpreter; after each import
``sys.modules`` is checked, so the first module that pulls in a ROS package is the one blamed.
"""

import json
import os
from pathlib import Path
import pkgutil
import subprocess
import sys

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGE = 'liteloc_ros'
ROS_LAYER = ('liteloc_ros.ros',)

_PROBE = r"""
import importlib
import json
import sys
import traceback



def ros_packages():
    tops = {m.split('.')[0] for m in sys.modules}
    loaded = set(sys.modules)
    return sorted(t for t in tops
                  if t == 'rclpy' or t.endswith(('_msgs', '_srvs', '_interfaces'))
                  or any(f'{t}.{sub}' in loaded for sub in ('msg', 'srv', 'action')))


results = {'baseline': ros_packages()}
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
        error = ''
    except BaseException:
        error = traceback.format_exc()
    results[name] = {'error': error, 'ros': ros_packages()}
print(json.dumps(results))
"""


def core_modules(root: Path = REPO / PACKAGE, prefix: str = PACKAGE):
    """
    List the importable modules under ``root`` without importing them.

    :param root: directory of the package ``prefix``
    :param prefix: dotted name of that package
    :return: dotted module names, the package itself first, the ROS layer left out
    """
    names = [prefix]
    for info in sorted(pkgutil.iter_modules([str(root)]), key=lambda m: m.name):
        name = f'{prefix}.{info.name}'
        if any(name == ros or name.startswith(ros + '.') for ros in ROS_LAYER):
            continue
        if info.ispkg:
            names.extend(core_modules(root / info.name, name))
        else:
            names.append(name)
    return names


CORE_MODULES = core_modules()


def run_probe(modules, path: Path):
    """
    Import ``modules`` in order in a fresh interpreter with ``path`` first on sys.path.

    :param modules: dotted module names
    :param path: directory that holds the top-level package
    :return: ``{'baseline': [ROS packages], name: {'error': str, 'ros': [ROS packages]}}``
    """
    env = dict(os.environ, PYTHONPATH=os.pathsep.join(
        [str(path)] + [p for p in [os.environ.get('PYTHONPATH')] if p]))
    proc = subprocess.run([sys.executable, '-c', _PROBE, json.dumps(modules)],
                          cwd=path, env=env, capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout.strip().splitlines()[-1])


@pytest.fixture(scope='module')
def import_results():
    return run_probe(CORE_MODULES, REPO)


def test_probe_blames_the_module_that_imports_rclpy_or_messages(tmp_path):
    pkg = tmp_path / 'fakepkg'
    (pkg / 'ros').mkdir(parents=True)
    (pkg / '__init__.py').write_text('')
    (pkg / 'calm.py').write_text('import math\n')
    (pkg / 'msgish.py').write_text('from geometry_msgs.msg import Pose  # noqa\n')
    (pkg / 'rosish.py').write_text('import rclpy\n')
    (pkg / 'broken.py').write_text('import not_a_module_anywhere\n')
    (pkg / 'ros' / '__init__.py').write_text('import rclpy\n')
    names = core_modules(pkg, 'fakepkg')
    assert names == ['fakepkg', 'fakepkg.broken', 'fakepkg.calm', 'fakepkg.msgish',
                     'fakepkg.ros', 'fakepkg.rosish']
    results = run_probe(names, tmp_path)
    assert results['fakepkg.calm'] == {'error': '', 'ros': []}
    assert 'ModuleNotFoundError' in results['fakepkg.broken']['error']
    assert 'geometry_msgs' in results['fakepkg.msgish']['ros']
    assert 'rclpy' in results['fakepkg.rosish']['ros']


def test_discovery_finds_core_and_skips_ros_layer():
    assert 'liteloc_ros.geometry' in CORE_MODULES
    assert 'liteloc_ros.camera' in CORE_MODULES
    assert 'liteloc_ros.gaussians.rendering' in CORE_MODULES
    assert 'liteloc_ros.localization.localizer' in CORE_MODULES
    assert not any(m == 'liteloc_ros.ros' or m.startswith('liteloc_ros.ros.')
                   for m in CORE_MODULES)


def test_interpreter_starts_without_rclpy(import_results):
    assert not import_results['baseline'], 'ROS packages imported at interpreter start-up'


@pytest.mark.parametrize('module', CORE_MODULES)
def test_core_module_imports_without_rclpy(import_results, module):
    result = import_results[module]
    assert not result['error'], f'importing {module} failed:\n{result["error"]}'
    assert not result['ros'], f'importing {module} imported {result["ros"]}'
