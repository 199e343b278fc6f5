# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Package metadata: package.xml, setup.py and setup.cfg agree, console scripts resolve."""

import ast
import configparser
from importlib import metadata
import os
from pathlib import Path
import runpy
import shutil
import subprocess
import sys

from catkin_pkg.package import parse_package
import liteloc_ros
import pytest
import setuptools

REPO = Path(__file__).resolve().parents[1]
CONSOLE_SCRIPTS = {
    'localizer': 'liteloc_ros.ros.node:main',
    'liteloc-map': 'liteloc_ros.mapping.pipeline:cli',
    'liteloc-eval': 'liteloc_ros.localization.evaluate:cli',
    'liteloc-bag': 'liteloc_ros.ros.bag:main',
    'liteloc-demo': 'liteloc_ros.ros.demo:main',
}


def setup_kwargs():
    """
    Run setup.py with ``setuptools.setup`` replaced by a recorder.

    :return: the keyword arguments setup.py passes to ``setup()``
    """
    recorded = {}
    cwd = os.getcwd()
    original = setuptools.setup
    setuptools.setup = recorded.update
    try:
        os.chdir(REPO)
        runpy.run_path(str(REPO / 'setup.py'), run_name='__main__')
    finally:
        setuptools.setup = original
        os.chdir(cwd)
    assert recorded, 'setup.py did not call setup()'
    return recorded


def entry_points():
    """Console scripts declared in setup.py as ``{name: 'module:function'}``."""
    scripts = setup_kwargs()['entry_points']['console_scripts']
    return dict(tuple(part.strip() for part in s.split('=', 1)) for s in scripts)


def test_package_xml_parses_and_matches_setup_py():
    pkg = parse_package(str(REPO / 'package.xml'))
    kwargs = setup_kwargs()
    assert pkg.package_format == 3
    assert pkg.name == kwargs['name'] == 'liteloc_ros'
    assert pkg.version == kwargs['version'] == liteloc_ros.__version__
    assert pkg.get_build_type() == 'ament_python'
    assert list(pkg.licenses) == ['Apache-2.0'] == [kwargs['license']]
    depends = {d.name for d in pkg.build_depends} & {d.name for d in pkg.exec_depends}
    assert {'rclpy', 'sensor_msgs', 'geometry_msgs', 'std_msgs', 'diagnostic_msgs',
            'lifecycle_msgs', 'nav_msgs', 'std_srvs', 'tf2_msgs', 'liteloc_msgs'} <= depends


def test_tf2_msgs_stand_in_package_xml_parses():
    pkg = parse_package(str(REPO / 'interfaces' / 'tf2_msgs' / 'package.xml'))
    assert pkg.name == 'tf2_msgs' and pkg.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in [g.name for g in pkg.member_of_groups]
    assert (REPO / 'interfaces' / 'tf2_msgs' / 'msg' / 'TFMessage.msg').read_text() == \
        'geometry_msgs/TransformStamped[] transforms\n'          # Jazzy's, verbatim


def test_interface_package_xml_parses():
    pkg = parse_package(str(REPO / 'interfaces' / 'liteloc_msgs' / 'package.xml'))
    assert pkg.name == 'liteloc_msgs'
    assert pkg.version == liteloc_ros.__version__
    assert pkg.get_build_type() == 'ament_cmake'
    assert 'rosidl_interface_packages' in [g.name for g in pkg.member_of_groups]
    assert 'rosidl_default_generators' in [d.name for d in pkg.buildtool_depends]


def test_console_scripts_declared():
    assert entry_points() == CONSOLE_SCRIPTS


@pytest.mark.parametrize('script', sorted(CONSOLE_SCRIPTS))
def test_console_script_target_is_defined(script):
    module, function = CONSOLE_SCRIPTS[script].split(':')
    path = REPO.joinpath(*module.split('.')).with_suffix('.py')
    assert path.is_file(), f'{script}: {path.relative_to(REPO)} does not exist'
    tree = ast.parse(path.read_text())
    functions = {n.name for n in tree.body if isinstance(n, ast.FunctionDef)}
    assert function in functions, f'{script}: {module} defines no top-level {function}()'


def test_installed_console_scripts_match_setup_py():
    try:
        dist = metadata.distribution('liteloc_ros')
    except metadata.PackageNotFoundError:
        pytest.skip('liteloc_ros is not pip-installed (run scripts/install.sh)')
    installed = {ep.name: ep.value for ep in dist.entry_points if ep.group == 'console_scripts'}
    assert installed == CONSOLE_SCRIPTS, 'stale install: rerun scripts/install.sh'


def test_setup_cfg_installs_scripts_where_ros2_run_looks():
    cfg = configparser.ConfigParser(interpolation=None)
    cfg.read(REPO / 'setup.cfg')
    assert cfg['develop']['script_dir'] == '$base/lib/liteloc_ros'
    assert cfg['install']['install_scripts'] == '$base/lib/liteloc_ros'
    markers = cfg['tool:pytest']['markers']
    for marker in ('linter', 'slow', 'gpu', 'shared', 'ros'):
        assert f'{marker}:' in markers


def test_data_files_ship_marker_manifest_and_config():
    data_files = dict(setup_kwargs()['data_files'])
    assert data_files['share/ament_index/resource_index/packages'] == ['resource/liteloc_ros']
    assert (REPO / 'resource' / 'liteloc_ros').is_file()
    assert data_files['share/liteloc_ros'] == ['package.xml']
    config = sorted(str(p.relative_to(REPO)) for pattern in ('*.yaml', '*.xml', '*.rviz')
                    for p in (REPO / 'config').glob(pattern))
    assert sorted(data_files['share/liteloc_ros/config']) == config


def test_packages_cover_subpackages_but_not_tests():
    packages = set(setup_kwargs()['packages'])
    expected = {'liteloc_ros'} | {
        'liteloc_ros.' + p.parent.relative_to(REPO / 'liteloc_ros').as_posix().replace('/', '.')
        for p in (REPO / 'liteloc_ros').glob('*/**/__init__.py')}
    assert packages == expected
    assert not any(p.startswith(('test', 'bench')) for p in packages)


def test_every_source_folder_is_a_package():
    # find_packages and colcon silently leave out a folder without __init__.py
    folders = {p.parent for p in (REPO / 'liteloc_ros').rglob('*.py')
               if '__pycache__' not in p.parts}
    missing = sorted(str(f.relative_to(REPO)) for f in folders
                     if not (f / '__init__.py').is_file())
    assert not missing, f'folders without __init__.py: {missing}'


@pytest.mark.slow
def test_colcon_workspace_finds_both_packages_and_installs_localizer(tmp_path):
    colcon = Path(sys.executable).parent / 'colcon'
    if not colcon.is_file():
        pytest.skip('colcon is not installed in this environment')
    src = tmp_path / 'ws' / 'src' / 'liteloc_ros'
    shutil.copytree(REPO, src, ignore=shutil.ignore_patterns(
        '.venv', '.git', 'build', 'install', 'log', '__pycache__', '*.egg-info', 'outputs'))
    ws = tmp_path / 'ws'
    base_paths = ['--base-paths', 'src', 'src/liteloc_ros/interfaces']
    listed = subprocess.run([str(colcon), 'list', *base_paths], cwd=ws, capture_output=True,
                            text=True, check=True).stdout
    types = dict(line.split()[::2] for line in listed.splitlines())
    assert types == {'liteloc_ros': '(ros.ament_python)', 'liteloc_msgs': '(ros.ament_cmake)'}
    # liteloc_msgs is built (by scripts/install.sh) into the venv; build only the Python package
    build = subprocess.run([str(colcon), 'build', '--base-paths', 'src'], cwd=ws,
                           capture_output=True, text=True, timeout=300)
    assert build.returncode == 0, build.stdout + build.stderr
    localizer = ws / 'install' / 'liteloc_ros' / 'lib' / 'liteloc_ros' / 'localizer'
    assert localizer.is_file() and os.access(localizer, os.X_OK)
    assert (ws / 'install' / 'liteloc_ros' / 'share' / 'liteloc_ros' / 'package.xml').is_file()


def test_install_system_ros_needs_a_sourced_jazzy(tmp_path):
    """--system-ros stops before creating anything when no apt ROS 2 Jazzy is sourced."""
    env = {k: v for k, v in os.environ.items() if k != 'ROS_DISTRO'}
    env['LITELOC_VENV'] = str(tmp_path / 'venv')
    run = subprocess.run(['bash', str(REPO / 'scripts' / 'install.sh'), '--system-ros'],
                         env=env, capture_output=True, text=True, timeout=60)
    assert run.returncode == 1 and 'source /opt/ros/jazzy/setup.bash' in run.stderr
    assert not (tmp_path / 'venv').exists()


def test_system_ros_constraints_leave_ros_numpy_and_opencv_to_apt():
    """The lock minus the ROS wheels and packages, numpy, OpenCV; every other pin stays."""
    script = REPO / 'scripts' / 'install.sh'
    run = subprocess.run(
        ['bash', '-c', f'source <(sed -n "/^system_ros_constraints()/,/^}}/p" {script}); '
         f'system_ros_constraints {REPO / "requirements" / "lock.txt"}'],
        capture_output=True, text=True, timeout=60, check=True)
    kept = {line.split('==')[0].lower() for line in run.stdout.splitlines()
            if '==' in line}
    for name in ('numpy', 'opencv-python-headless', 'rclpy', 'std_msgs', 'std_srvs',
                 'rcl_interfaces', 'ros-jazzy-rclpy', 'rosidl_parser', 'colcon-core', 'cmake'):
        assert name not in kept, name
    system_ros = [line.split('==')[0].lower() for line in
                  (REPO / 'requirements' / 'system-ros.txt').read_text().splitlines()
                  if '==' in line and not line.startswith('#')]
    assert system_ros[0] == 'numpy' and set(system_ros[1:]) <= kept
    assert not any(name.startswith('ros') and name != 'rosbags' for name in kept)
