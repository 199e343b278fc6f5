# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
LiteLoc visual localization on a compact colour-free Gaussian feature map.

Two pipelines, ``mapping`` and ``localization``, over one Gaussian field and renderer
(``gaussians``), with a thin ROS 2 layer (``ros``), the only subpackage that imports rclpy or
ROS messages. Entry point of the library: ``from liteloc_ros.localization import Localizer``.
"""

import os
import sys

# torch's OpenMP workers spin after each parallel region and starve the numba rasterizer's
# threads (docs/decisions/localization.md). It must be set before torch is first imported, so
# this module imports nothing heavy; a value the user set wins.
os.environ.setdefault('OMP_WAIT_POLICY', 'PASSIVE')

#: ``LITELOC_CPU_ISA=avx2`` limits every library to AVX2 code (no AVX-512, no AMX, no bf16
#: path): the settings below, each unless the user set it. torch, oneDNN, MKL and numba read
#: them once, when first imported, so they are set here; :mod:`liteloc_ros.cpu` reports them.
PORTABLE_ENV = {
    'ATEN_CPU_CAPABILITY': 'avx2',
    'ONEDNN_MAX_CPU_ISA': 'AVX2',
    'MKL_ENABLE_INSTRUCTIONS': 'AVX2',
    'NUMBA_CPU_NAME': 'haswell',
    'NUMBA_CPU_FEATURES': ('+64bit,+avx,+avx2,+bmi,+bmi2,+cmov,+crc32,+cx16,+cx8,+f16c,+fma,'
                           '+fsgsbase,+fxsr,+invpcid,+lzcnt,+mmx,+movbe,+pclmul,+popcnt,+rdrnd,'
                           '+sahf,+sse,+sse2,+sse3,+sse4.1,+sse4.2,+ssse3,+xsave,+xsaveopt,'
                           '-avx512f,-avx512bw,-avx512vl,-avx512dq,-avx512bf16,-avx512fp16,'
                           '-amx-tile,-amx-bf16,-amx-int8'),
}
CPU_ISA_CHOICES = ('native', 'avx2')
_isa = os.environ.get('LITELOC_CPU_ISA', 'native').strip().lower() or 'native'
if _isa not in CPU_ISA_CHOICES:
    raise ValueError(f'LITELOC_CPU_ISA must be one of {CPU_ISA_CHOICES}, got {_isa!r}')
if _isa == 'avx2':
    for _key, _value in PORTABLE_ENV.items():
        os.environ.setdefault(_key, _value)

#: numba's on-disk cache of the compiled kernels, inside the virtual environment (where
#: ``scripts/install.sh`` fills it: :mod:`liteloc_ros.precompile`), so the first run after an
#: install compiles nothing. Outside a venv, or where the user set ``NUMBA_CACHE_DIR``, numba
#: decides; a folder that cannot be written makes numba fall back to its own.
NUMBA_CACHE_SUBDIR = os.path.join('var', 'liteloc', 'numba-cache')
if sys.prefix != sys.base_prefix:
    os.environ.setdefault('NUMBA_CACHE_DIR', os.path.join(sys.prefix, NUMBA_CACHE_SUBDIR))

__version__ = '0.1.0'
