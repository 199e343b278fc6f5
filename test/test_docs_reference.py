# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
The reference pages in ``docs/`` list what the code declares, so that they cannot drift.

- ``docs/node.md``: every node parameter (``PARAMETERS``, mirrored in
  ``config/localizer.yaml``) with its default and when it may change, and every topic and
  service a configured node creates;
- ``docs/mapping.md`` and ``docs/evaluation.md``: every option of the console scripts'
  argparse parsers (``liteloc-map``, ``liteloc-eval``, the ``liteloc-bag`` subcommands,
  ``liteloc-demo``);
- the parameter files in ``config/`` for Nav2 and robot_localization use only the node's
  parameters, frames and topics;
- the README's troubleshooting table names every status and every ``/diagnostics`` message.

A failure names what is missing and the page it belongs on.
"""

import argparse
import ast
from importlib import import_module
from pathlib import Path
import re
from typing import Dict, List, Set, Tuple

import pytest
from test_package import setup_kwargs
import yaml

REPO = Path(__file__).resolve().parents[1]
DOCS = REPO / 'docs'

#: console script -> (module of its ``build_parser``, page, heading of its options section);
#: a ``liteloc-bag`` subcommand is ``liteloc-bag <name>``. ``localizer`` takes ROS arguments
#: (its parameters are checked against docs/node.md instead).
CLI_PAGES: Dict[str, Tuple[str, str, str]] = {
    'liteloc-map': ('liteloc_ros.mapping.pipeline', 'mapping.md', 'Options'),
    'liteloc-eval': ('liteloc_ros.localization.evaluate', 'evaluation.md', '`liteloc-eval`'),
    'liteloc-bag': ('liteloc_ros.ros.bag', 'evaluation.md', '`liteloc-bag {sub}'),
    'liteloc-demo': ('liteloc_ros.ros.demo', 'evaluation.md', '`liteloc-demo`'),
}
NODE_SCRIPT = 'localizer'
#: rclpy's own entities of every node: not the node's interface, not documented per node.
RCLPY_TOPICS = {'/parameter_events', '/rosout'}
RCLPY_SERVICES = {'describe_parameters', 'get_parameter_types', 'get_parameters',
                  'get_type_description', 'list_parameters', 'set_parameters',
                  'set_parameters_atomically'}
#: rclpy declares these on every node.
RCLPY_PARAMETERS = {'use_sim_time', 'start_type_description_service'}
#: the topics and services the node keeps absolute; every other name is relative.
ABSOLUTE = {'/tf', '/tf_static', '/diagnostics'}


def console_scripts() -> Dict[str, str]:
    """Name -> ``module:function`` of setup.py's console scripts."""
    scripts = setup_kwargs()['entry_points']['console_scripts']
    return dict(s.replace(' ', '').split('=', 1) for s in scripts)


def section(page: str, title: str) -> str:
    """
    Text of the section of ``docs/<page>`` whose heading starts with ``title``.

    The section runs to the next heading of the same or a higher level.
    """
    lines = (DOCS / page).read_text().splitlines()
    for i, line in enumerate(lines):
        m = re.match(r'(#+) (.*)', line)
        if m and m.group(2).startswith(title):
            level = len(m.group(1))
            end = next((j for j in range(i + 1, len(lines))
                        if re.match(r'#{1,%d} ' % level, lines[j])), len(lines))
            return '\n'.join(lines[i:end])
    raise AssertionError(f'docs/{page} has no section "{title}..."')


def table_rows(text: str) -> List[List[str]]:
    """Cells of the body rows of the markdown tables in ``text`` (header and rule left out)."""
    rows, position = [], 0            # position: the line's index within its table
    for line in text.splitlines():
        if not line.startswith('|'):
            position = 0
            continue
        if position >= 2:
            rows.append([c.strip() for c in re.split(r'(?<!\\)\|', line.strip())[1:-1]])
        position += 1
    return rows


def documented_options(text: str) -> Set[str]:
    """Option strings written in backquotes in the first cell of the tables of ``text``."""
    return {opt for row in table_rows(text)
            for opt in re.findall(r'`(-{1,2}[A-Za-z][\w-]*)', row[0])}


def parser_options(parser: argparse.ArgumentParser) -> Set[str]:
    """Every option string of a parser (``-h`` / ``--help`` left out)."""
    return {s for a in parser._actions if not isinstance(a, argparse._HelpAction)
            for s in a.option_strings}


def subparsers(parser: argparse.ArgumentParser) -> Dict[str, argparse.ArgumentParser]:
    """Subcommand name -> parser ({} for a parser without subcommands)."""
    for a in parser._actions:
        if isinstance(a, argparse._SubParsersAction):
            return dict(a.choices)
    return {}


def test_every_console_script_has_a_reference_page():
    scripts = console_scripts()
    assert set(scripts) == set(CLI_PAGES) | {NODE_SCRIPT}, (
        'a console script was added or removed: give it a page and a row in CLI_PAGES')
    for name, (module, _, _) in CLI_PAGES.items():
        assert scripts[name].split(':')[0] == module, name


@pytest.mark.parametrize('script', sorted(CLI_PAGES))
def test_every_cli_option_is_on_its_page(script):
    module, page, title = CLI_PAGES[script]
    parser = import_module(module).build_parser()
    subs = subparsers(parser)
    targets = {title.format(sub=n): p for n, p in subs.items()} if subs else {title: parser}
    for heading, p in sorted(targets.items()):
        missing = parser_options(p) - documented_options(section(page, heading))
        assert not missing, (f'{script}: options {sorted(missing)} are not in the option '
                             f'table of docs/{page}, section "{heading}..."')


def _format_default(value) -> str:
    """Write a parameter default as docs/node.md does (YAML spelling)."""
    if isinstance(value, bool):
        return 'true' if value else 'false'
    if isinstance(value, str):
        return value if value else "''"
    if isinstance(value, (list, tuple)):
        return '[' + ', '.join(_format_default(v) for v in value) + ']'
    return repr(value)


def _node_parameter_rows() -> Dict[str, List[str]]:
    rows = table_rows(section('node.md', 'Parameters'))
    return {row[0].strip('`'): row for row in rows if re.fullmatch(r'`\w+`', row[0])}


def test_every_node_parameter_is_on_the_node_page():
    from liteloc_ros.ros.params import PARAMETERS
    rows = _node_parameter_rows()
    for spec in PARAMETERS:
        assert spec.name in rows, f"parameter '{spec.name}' is missing from docs/node.md"
        default, when = rows[spec.name][1], rows[spec.name][2]
        assert default == f'`{_format_default(spec.default)}`', (
            f"docs/node.md gives '{spec.name}' the default {default}, the code "
            f'{_format_default(spec.default)}')
        assert when == spec.when, f"docs/node.md: '{spec.name}' is {spec.when}, not {when}"
    assert set(rows) == {spec.name for spec in PARAMETERS}, (
        f'docs/node.md lists parameters the node does not declare: '
        f'{sorted(set(rows) - {spec.name for spec in PARAMETERS})}')


def test_every_parameter_of_the_yaml_mirror_is_on_the_node_page():
    yaml_params = yaml.safe_load((REPO / 'config' / 'localizer.yaml').read_text())
    names = set(yaml_params['/**']['ros__parameters'])
    missing = names - set(_node_parameter_rows())
    assert not missing, (f'parameters of config/localizer.yaml missing from docs/node.md: '
                         f'{sorted(missing)}')


def _local_name(name: str) -> str:
    """Write a resolved topic or service name of the node as docs/node.md does."""
    if name in ABSOLUTE:
        return name
    for private in ('/localizer/', 'localizer/', '~/'):
        if name.startswith(private):
            return '~/' + name[len(private):]
    return name.lstrip('/')


@pytest.mark.ros
def test_every_topic_service_and_declared_parameter_is_on_the_node_page(scripted):
    """Two configured nodes between them create every topic, service and parameter it has."""
    text = (DOCS / 'node.md').read_text()
    named = set(re.findall(r'`([~/\w][\w/~]*)`', text))
    seen_topics, seen_services, declared = set(), set(), set()
    for overrides in ({'base_frame': 'base_link', 'publish_tf': True, 'imu_topic': 'imu/data'},
                      {'image_transport': 'compressed'}):
        _, _, node = scripted(image_pub=overrides.get('image_transport', 'raw'), **overrides)
        assert node.configured
        seen_topics |= {p.topic_name for p in node.publishers}
        seen_topics |= {s.topic_name for s in node.subscriptions}
        seen_services |= {s.srv_name for s in node.services}
        declared |= set(node._parameters) - RCLPY_PARAMETERS
    topics = {_local_name(t) for t in seen_topics - RCLPY_TOPICS}
    services = {_local_name(s) for s in seen_services}
    services = {s for s in services if s.split('/')[-1] not in RCLPY_SERVICES}
    assert {'liteloc/pose', '~/load_map', '/tf'} <= topics | services     # the probe works
    assert not topics - named, f'topics missing from docs/node.md: {sorted(topics - named)}'
    assert not services - named, (
        f'services missing from docs/node.md: {sorted(services - named)}')
    missing = declared - set(_node_parameter_rows())
    assert not missing, f'declared parameters missing from docs/node.md: {sorted(missing)}'


@pytest.mark.parametrize('name', ['robot_localization.yaml', 'nav2_localization.yaml'])
def test_nav2_parameter_files_use_the_nodes_parameters(name):
    from liteloc_ros.ros.node import NODE_NAME
    from liteloc_ros.ros.params import SPECS
    doc = yaml.safe_load((REPO / 'config' / name).read_text())
    ours = doc[NODE_NAME]['ros__parameters']
    for key, value in ours.items():
        assert key in SPECS, f'config/{name}: {key} is not a localizer parameter'
        assert type(value) is type(SPECS[key].default), f'config/{name}: {key}: {value!r}'
    frames = {k: ours.get(k, SPECS[k].default)
              for k in ('map_frame', 'odom_frame', 'base_frame')}
    assert frames['base_frame'], f'config/{name}: Nav2 needs the base pose (base_frame)'
    if name == 'robot_localization.yaml':
        ekf = doc['ekf_filter_node_map']['ros__parameters']
        assert ekf['world_frame'] == ekf['map_frame'] == frames['map_frame']
        assert ekf['odom_frame'] == frames['odom_frame']
        assert ekf['base_link_frame'] == frames['base_frame']
        assert ekf['pose0'] == '/' + ours.get('pose_topic', SPECS['pose_topic'].default)
        assert ours['publish_tf'] is False     # the EKF publishes map -> odom
    else:
        manager = doc['lifecycle_manager_localization']['ros__parameters']
        assert NODE_NAME in manager['node_names'] and manager['bond_timeout'] == 0.0
        assert ours['autostart'] is False and ours['publish_tf'] is True
    assert f'config/{name}' in (DOCS / 'node.md').read_text()


def _status_names() -> List[str]:
    """Return the status constants of LocalizationStatus (``OK``, ``LOST``, ...)."""
    text = (REPO / 'msg' / 'LocalizationStatus.msg').read_text()
    block = text.split('# status values', 1)[1].split('\n\n', 1)[0]
    return re.findall(r'uint8 (\w+) = \d+', block)


def _diagnostic_messages() -> List[str]:
    """Return the messages of the node's /diagnostics status (the literal part of each)."""
    tree = ast.parse((REPO / 'liteloc_ros' / 'ros' / 'node.py').read_text())
    fn = next(n for n in ast.walk(tree)
              if isinstance(n, ast.FunctionDef) and n.name == '_diagnostic_level')
    out = []
    for ret in (n for n in ast.walk(fn) if isinstance(n, ast.Return)):
        message = ret.value.elts[1]
        if isinstance(message, ast.JoinedStr):
            message = message.values[0]
        out.append(message.value)
    return out


def test_readme_troubleshooting_names_every_status_and_diagnostic():
    text = section_of_readme('Troubleshooting')
    statuses = _status_names()
    assert 'WAITING_FOR_TRANSFORM' in statuses and 'OK' in statuses
    for name in statuses:
        assert f'`{name}`' in text, f'status {name} is missing from the README troubleshooting'
    messages = _diagnostic_messages()
    assert 'unconfigured' in messages
    for message in messages:
        assert f'`{message.strip()}' in text, (
            f"/diagnostics message '{message}' is missing from the README troubleshooting")


def section_of_readme(title: str) -> str:
    """Return the README's ``## title`` section."""
    text = (REPO / 'README.md').read_text()
    m = re.search(r'^## ' + re.escape(title) + r'.*?(?=^## |\Z)', text, re.M | re.S)
    assert m, f'README.md has no "## {title}" section'
    return m.group(0)


def test_readme_starts_with_the_two_commands():
    text = (REPO / 'README.md').read_text()
    first_block = text.split('```bash\n', 1)[1].split('```', 1)[0]
    assert [line.split()[0] for line in first_block.splitlines() if line.strip()] == \
        ['scripts/demo.sh', 'scripts/test.sh']


def test_links_between_the_pages_resolve():
    """Every relative link of the README and docs/*.md to a page or a file exists."""
    pages = [REPO / 'README.md'] + sorted(DOCS.glob('*.md')) + sorted(DOCS.glob('*/*.md'))
    for page in pages:
        for target in re.findall(r'\]\(([^)#\s]+)(?:#[^)]*)?\)', page.read_text()):
            if re.match(r'\w+://', target) or target.endswith('.png'):
                continue                  # pictures are made by scripts; checked elsewhere
            assert (page.parent / target).exists(), f'{page.relative_to(REPO)} -> {target}'
