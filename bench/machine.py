"""The machine line every benchmark prints beside its figures: CPU model, cores, caches, load.

Speed figures mean little without the machine they were measured on (the project is checked
on x86-64 CPUs of different models), so each bench script calls `print_machine()` first.
Read from /proc/cpuinfo and /sys (Linux); fields that cannot be read are given as '?'.
"""

import glob
import os
import platform


def _read(path):
    try:
        with open(path) as f:
            return f.read().strip()
    except OSError:
        return None


def cpu_model():
    """The CPU model name (str)."""
    text = _read('/proc/cpuinfo') or ''
    for line in text.splitlines():
        if line.startswith('model name'):
            return line.split(':', 1)[1].strip()
    return platform.processor() or '?'


def caches():
    """Cache sizes of cpu0 as {'L1d': '48K', 'L2': '2048K', 'L3': '...'} (per instance)."""
    out = {}
    for index in sorted(glob.glob('/sys/devices/system/cpu/cpu0/cache/index*')):
        level = _read(f'{index}/level')
        kind = _read(f'{index}/type')
        size = _read(f'{index}/size')
        if level is None or size is None or kind == 'Instruction':
            continue
        name = f'L{level}' + ('d' if kind == 'Data' else '')
        out[name] = size
    return out


def machine_line():
    """One line: 'machine: <model>, N cores (M usable), L1d 48K, L2 2048K, L3 ..., load a b c'."""
    usable = len(os.sched_getaffinity(0)) if hasattr(os, 'sched_getaffinity') else '?'
    cache = ', '.join(f'{k} {v}' for k, v in caches().items()) or 'caches ?'
    try:
        load = ' '.join(f'{x:.2f}' for x in os.getloadavg())
    except OSError:
        load = '?'
    return (f'machine: {cpu_model()}, {os.cpu_count()} cores ({usable} usable), '
            f'{cache} (per instance), load {load}')


def print_machine():
    """Print the machine line (call before any figure)."""
    print(machine_line(), flush=True)


if __name__ == '__main__':
    print_machine()
