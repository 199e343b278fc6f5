# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the install-time kernel compile (:mod:`liteloc_ros.precompile`) and its cache."""

import inspect
import json
import os
from pathlib import Path
import subprocess
import sys

from liteloc_ros import NUMBA_CACHE_SUBDIR, precompile
from liteloc_ros.mapfile import load_map, save_map
import numba
import pytest

REPO = Path(__file__).resolve().parents[1]
SOURCES = [REPO / 'liteloc_ros' / 'gaussians' / '_backend_numba.py',
           REPO / 'liteloc_ros' / 'localization' / '_kernels.py']


def _cache_dir_of_a_fresh_process(**env) -> str:
    base = {k: v for k, v in os.environ.items() if k != 'NUMBA_CACHE_DIR'}
    code = 'import os, liteloc_ros; print(os.environ.get("NUMBA_CACHE_DIR", ""))'
    return subprocess.run([sys.executable, '-c', code], env=dict(base, **env), text=True,
                          capture_output=True, check=True, cwd=REPO).stdout.strip()


@pytest.mark.skipif(sys.prefix == sys.base_prefix, reason='not in a virtual environment')
def test_the_package_points_numba_at_the_venv_unless_the_user_did():
    assert _cache_dir_of_a_fresh_process() == os.path.join(sys.prefix, NUMBA_CACHE_SUBDIR)
    assert _cache_dir_of_a_fresh_process(NUMBA_CACHE_DIR='/tmp/mine') == '/tmp/mine'


def test_the_synthetic_map_is_a_valid_map(tmp_path):
    m = precompile.synthetic_map(num=500)
    back = load_map(save_map(tmp_path / 'w.liteloc', m))
    assert back.field.num == 500 and back.field.dim == precompile.BACKBONE['dim']
    assert back.views['T_cw'].shape == (8, 4, 4) and back.landmark_ids.numel() == 63


def test_signatures_name_every_kernel_of_the_package():
    decorated = sum(p.read_text().count('@numba.njit(') for p in SOURCES)
    assert len(precompile.signatures()) == decorated


def test_the_install_entry_point_compiles_or_loads_every_kernel(capsys):
    assert precompile.main(['--quiet']) == 0
    rec = json.loads(capsys.readouterr().out)
    assert rec['cache_dir'] == (numba.config.CACHE_DIR or None)
    assert set(rec['seconds']) == {'localizer_warm_up', 'tracker_warm_up', 'mapping_step'}
    assert set(rec['compiled']) <= set(rec['kernels'])
    # a kernel without a signature must be one that only other compiled kernels call (its
    # code is inside theirs) or that is always inlined
    ks = precompile.kernels()
    callers = ''.join(inspect.getsource(ks[k].py_func) for k, sigs in rec['kernels'].items()
                      if sigs)
    missing = [k for k, sigs in rec['kernels'].items() if not sigs
               and ks[k].targetoptions.get('inline') != 'always'
               and f'{k.rsplit(".", 1)[1]}(' not in callers]
    assert not missing, f'kernels the install would not compile: {missing}'
