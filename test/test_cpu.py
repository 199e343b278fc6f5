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

"""Tests of the run-time CPU dispatch and of the ``LITELOC_CPU_ISA`` switch."""

import json
import os
from pathlib import Path
import subprocess
import sys

from liteloc_ros import cpu, PORTABLE_ENV
import pytest

REPO = Path(__file__).resolve().parents[1]


def run_python(args, **env):
    """Run the venv's Python on ``args`` in a fresh interpreter with extra environment."""
    full = dict(os.environ)
    for key in ('LITELOC_CPU_ISA', *PORTABLE_ENV):
        full.pop(key, None)
    full.update(env)
    full['PYTHONPATH'] = os.pathsep.join([str(REPO), full.get('PYTHONPATH', '')])
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, env=full,
                          cwd=str(REPO), timeout=300)


def report(**env):
    out = run_python(['-m', 'liteloc_ros.cpu'], **env)
    assert out.returncode == 0, out.stderr
    return json.loads(out.stdout)


def test_avx2_switch_limits_torch_numba_onednn_and_mkl():
    rep = report(LITELOC_CPU_ISA='avx2')
    assert rep['isa'] == 'avx2'
    assert rep['bf16'] is False
    assert rep['torch_capability'] in ('AVX2', 'DEFAULT', 'NO AVX')
    assert rep['numba_cpu'] == 'haswell'
    assert rep['env'] == PORTABLE_ENV


def test_avx2_switch_keeps_what_the_user_set():
    rep = report(LITELOC_CPU_ISA='avx2', NUMBA_CPU_NAME='generic', ONEDNN_MAX_CPU_ISA='SSE41')
    assert rep['numba_cpu'] == 'generic'
    assert rep['env']['ONEDNN_MAX_CPU_ISA'] == 'SSE41'
    assert rep['env']['ATEN_CPU_CAPABILITY'] == 'avx2'


def test_native_setting_enables_bf16_exactly_where_the_cpu_has_it():
    rep = report()
    assert rep['isa'] == 'native'
    assert all(v is None for v in rep['env'].values())
    hardware = bool({'avx512_bf16', 'amx_bf16'} & set(rep['flags']))
    assert rep['bf16_hardware'] is hardware
    assert rep['bf16'] is (hardware and rep['torch_capability'].startswith('AVX512'))


def test_unknown_switch_value_is_a_one_line_error():
    out = run_python(['-c', 'import liteloc_ros'], LITELOC_CPU_ISA='avx9')
    assert out.returncode != 0
    assert out.stderr.strip().splitlines()[-1].startswith(
        "ValueError: LITELOC_CPU_ISA must be one of ('native', 'avx2'), got 'avx9'")


def test_use_bf16_follows_the_precision_argument():
    assert cpu.use_bf16('fp32') is False
    assert cpu.use_bf16('bf16') is True
    assert cpu.use_bf16('auto') is cpu.cpu_info().bf16
    assert cpu.use_bf16('auto', device='meta') is False
    with pytest.raises(ValueError, match='precision'):
        cpu.use_bf16('fp16')


def test_flags_are_read_on_x86_and_arm(tmp_path):
    x86 = tmp_path / 'x86'
    x86.write_text('processor\t: 0\nflags\t\t: fpu avx2 avx512_bf16\n\nflags\t: other\n')
    arm = tmp_path / 'arm'
    arm.write_text('processor\t: 0\nFeatures\t: fp asimd bf16\n')
    assert cpu._read_flags(str(x86)) == {'fpu', 'avx2', 'avx512_bf16'}
    assert cpu._read_flags(str(arm)) == {'fp', 'asimd', 'bf16'}
    assert cpu._read_flags(str(tmp_path / 'missing')) == frozenset()
