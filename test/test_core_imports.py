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
The core stays ROS-free: no module outside ``node.py`` and ``tools/`` imports rclpy.

Modules are discovered from the source tree (so modules added later are covered) and
imported one after another in a fresh interpreter; after each import ``sys.modules`` is
checked, so the first module that pulls in rclpy is the one blamed.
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
ROS_LAYER = ('liteloc_ros.node', 'liteloc_ros.tools')

_PROBE = r"""
import importlib
import json
import sys
import traceback

results = {'baseline': 'rclpy' in sys.modules}
for name in json.loads(sys.argv[1]):
    try:
        importlib.import_module(name)
        error = ''
    except BaseException:
        error = traceback.format_exc()
    results[name] = {'error': error, 'rclpy': 'rclpy' in sys.modules}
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
    :return: ``{'baseline': bool, name: {'error': str, 'rclpy': bool}}``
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


def test_probe_blames_the_module_that_imports_rclpy(tmp_path):
    pkg = tmp_path / 'fakepkg'
    (pkg / 'tools').mkdir(parents=True)
    (pkg / '__init__.py').write_text('')
    (pkg / 'plain.py').write_text('import math\n')
    (pkg / 'rosish.py').write_text('import rclpy\n')
    (pkg / 'broken.py').write_text('import not_a_module_anywhere\n')
    (pkg / 'tools' / '__init__.py').write_text('import rclpy\n')
    names = core_modules(pkg, 'fakepkg')
    assert names == ['fakepkg', 'fakepkg.broken', 'fakepkg.plain', 'fakepkg.rosish',
                     'fakepkg.tools']
    results = run_probe(names, tmp_path)
    assert results['fakepkg.plain'] == {'error': '', 'rclpy': False}
    assert 'ModuleNotFoundError' in results['fakepkg.broken']['error']
    assert results['fakepkg.rosish']['rclpy']


def test_discovery_finds_core_and_skips_ros_layer():
    assert 'liteloc_ros.geometry' in CORE_MODULES
    assert 'liteloc_ros.camera' in CORE_MODULES
    assert not any(m == 'liteloc_ros.node' or m.startswith('liteloc_ros.tools')
                   for m in CORE_MODULES)


def test_interpreter_starts_without_rclpy(import_results):
    assert not import_results['baseline'], 'rclpy is imported at interpreter start-up'


@pytest.mark.parametrize('module', CORE_MODULES)
def test_core_module_imports_without_rclpy(import_results, module):
    result = import_results[module]
    assert not result['error'], f'importing {module} failed:\n{result["error"]}'
    assert not result['rclpy'], f'importing {module} imported rclpy'
