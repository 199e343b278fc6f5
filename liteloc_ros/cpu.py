# SPDX-License-Identifier: Apache-2.0
# Copyright 2026 The liteloc_ros Authors

"""
Run-time CPU dispatch: what this CPU has, and which kernel paths the localizer takes.

Reduced precision (bfloat16 products with float32 accumulation) is used only where the CPU
executes it in hardware (``avx512_bf16`` or AMX on x86): elsewhere, on AVX2-only CPUs and on
ARM, it is emulated and slower than float32, so float32 runs. ``LITELOC_CPU_ISA=avx2`` (read by
``liteloc_ros/__init__.py`` before torch and numba load) turns every AVX-512 / AMX path off,
the bf16 paths included; :func:`cpu_report` says what was decided
(``python -m liteloc_ros.cpu`` prints it).
"""

from dataclasses import asdict, dataclass
import functools
import json
import os
import platform
from typing import Any, Dict, FrozenSet, Optional

import torch

from . import CPU_ISA_CHOICES, PORTABLE_ENV

try:  # numba is optional (the kernels that need it have torch fall-backs)
    from llvmlite import binding as llvm
    import numba
except ImportError:
    numba = None

#: CPU flags (``/proc/cpuinfo``) that execute bfloat16 products in hardware.
BF16_FLAGS = ('avx512_bf16', 'amx_bf16')
#: Values of the ``precision`` arguments of the kernels that take one.
PRECISIONS = ('auto', 'fp32', 'bf16')


@dataclass(frozen=True)
class CpuInfo:
    """
    What the CPU has and what this process uses.

    :param machine: ``platform.machine()``, e.g. ``'x86_64'``, ``'aarch64'``
    :param isa: the ``LITELOC_CPU_ISA`` setting, ``'native'`` or ``'avx2'``
    :param flags: the CPU's feature flags (``/proc/cpuinfo``; empty where unreadable)
    :param torch_capability: the vector ISA of torch's own kernels, e.g. ``'AVX512'``
    :param numba_cpu: the CPU name numba compiles for (``'none'`` without numba)
    :param bf16_hardware: the CPU executes bfloat16 products in hardware
    :param bf16: the bf16 paths are on (hardware, and not turned off by the ISA switch)
    """

    machine: str
    isa: str
    flags: FrozenSet[str]
    torch_capability: str
    numba_cpu: str
    bf16_hardware: bool
    bf16: bool


def _read_flags(path: str = '/proc/cpuinfo') -> FrozenSet[str]:
    """Feature flags of the first CPU in ``path`` (x86 ``flags``, ARM ``Features``)."""
    try:
        with open(path, encoding='utf-8', errors='replace') as f:
            for line in f:
                key, _, value = line.partition(':')
                if key.strip() in ('flags', 'Features'):
                    return frozenset(value.split())
    except OSError:
        pass
    return frozenset()


@functools.lru_cache(maxsize=None)
def cpu_info() -> CpuInfo:
    """Return this process's :class:`CpuInfo` (computed once)."""
    isa = os.environ.get('LITELOC_CPU_ISA', 'native').strip().lower() or 'native'
    flags = _read_flags()
    capability = str(torch.backends.cpu.get_cpu_capability())
    hardware = any(f in flags for f in BF16_FLAGS)
    # torch limited to AVX2 (by the switch or by ATEN_CPU_CAPABILITY) runs bf16 emulated
    bf16 = hardware and isa == 'native' and capability.upper().startswith('AVX512')
    numba_cpu = 'none' if numba is None else numba.config.CPU_NAME or llvm.get_host_cpu_name()
    return CpuInfo(platform.machine(), isa, flags, capability, str(numba_cpu), hardware, bf16)


def use_bf16(precision: str = 'auto', device: Optional[torch.device] = None) -> bool:
    """
    Whether a kernel with this ``precision`` argument runs its bf16 path.

    :param precision: ``'auto'`` (bf16 only where :func:`cpu_info` enables it), ``'fp32'`` or
        ``'bf16'`` (forced; correct on any CPU, slow without hardware support)
    :param device: device of the tensors; ``'auto'`` keeps float32 off the CPU
    :return: True for the bf16 path
    :raises ValueError: for an unknown precision
    """
    if precision not in PRECISIONS:
        raise ValueError(f'precision must be one of {PRECISIONS}, got {precision!r}')
    if precision != 'auto':
        return precision == 'bf16'
    if device is not None and torch.device(device).type != 'cpu':
        return False
    return cpu_info().bf16


def cpu_report() -> Dict[str, Any]:
    """Return :func:`cpu_info` as a JSON-ready dict, with the relevant flags and variables."""
    info = asdict(cpu_info())
    wanted = ('avx2', 'fma', 'avx512f', 'avx512bw', 'avx512_bf16', 'avx512_fp16', 'amx_tile',
              'amx_bf16', 'asimd', 'bf16', 'sve')
    info['flags'] = sorted(f for f in info['flags'] if f in wanted)
    info['choices'] = list(CPU_ISA_CHOICES)
    info['env'] = {k: os.environ.get(k) for k in PORTABLE_ENV}
    return info


if __name__ == '__main__':
    print(json.dumps(cpu_report(), indent=1))
