# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""Tests of the run-time CPU dispatch and of the ``LITELOC_CPU_ISA`` switch."""

import json
import os
from pathlib import Path
import subprocess
import sys

from liteloc_ros import cpu, PORTABLE_ENV
import pytest
import torch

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


PATHS_SCRIPT = """
import json, sys
import torch
import torch.nn.functional as F
from liteloc_ros.cpu import cpu_info
from liteloc_ros.localization.matching import coarse_match, sparse_match
from liteloc_ros.networks.features import DescriptorExtractor
g = torch.Generator().manual_seed(0)
grid = F.normalize(F.avg_pool2d(torch.randn(1, 64, 30, 40, generator=g), 3, 1, 1)[0], dim=0)
q = grid.permute(1, 2, 0).contiguous()
r = F.normalize(torch.roll(q, (1, 2), (0, 1)) + 0.4 * F.normalize(
    torch.randn(30, 40, 64, generator=g), dim=-1), dim=-1)
land = F.normalize(torch.randn(2000, 64, generator=g), dim=1)
kp = F.normalize(land[:300] + 0.05 * torch.randn(300, 64, generator=g), dim=1)
img = (torch.rand(96, 128, 3, generator=g) * 255).to(torch.uint8).numpy()
c = coarse_match(q, r, precision='auto')
s = sparse_match(kp, land)
d = DescriptorExtractor('xfeat', long_side=128, precision='auto')(img)
json.dump({'bf16': cpu_info().bf16, 'coarse': [c.query_idx.tolist(), c.rendered_idx.tolist(),
           c.confidence.tolist()], 'sparse': s.landmark_idx.tolist(),
           'desc': d.reshape(-1).tolist()}, open(sys.argv[1], 'w'))
"""


def test_fast_and_portable_paths_agree(tmp_path):
    outs = {}
    for isa in ('native', 'avx2'):
        path = tmp_path / f'{isa}.json'
        run = run_python(['-c', PATHS_SCRIPT, str(path)], LITELOC_CPU_ISA=isa)
        assert run.returncode == 0, run.stderr
        outs[isa] = json.loads(path.read_text())
    fast, portable = outs['native'], outs['avx2']
    assert portable['bf16'] is False
    # the bf16 tolerances of test_matching and test_features; float32 on both sides agrees
    # to round-off (AVX-512 and AVX2 kernels sum in different orders)
    a = dict(zip(zip(*portable['coarse'][:2]), portable['coarse'][2]))
    b = dict(zip(zip(*fast['coarse'][:2]), fast['coarse'][2]))
    shared = set(a) & set(b)
    assert len(a) > 300 and len(shared) >= 0.95 * len(set(a) | set(b))
    assert all(abs(a[k] - b[k]) <= 0.03 * a[k] for k in shared)
    assert fast['sparse'] == portable['sparse']
    da = torch.tensor(portable['desc']).reshape(64, -1)
    db = torch.tensor(fast['desc']).reshape(64, -1)
    assert (da * db).sum(0).min() >= 0.99
