"""Compile (or load from numba's cache) every numba kernel of slvs_phase.

scripts/bootstrap.sh (step 4) runs `python -m slvs_phase.warmup` once per change of the
kernel sources, so that node processes and tests load the compiled kernels (about a second)
instead of each compiling them (a minute of CPU from an empty cache). Each kernel module
has a self-contained `warm_up()` that builds its own small inputs; this module only calls
them, so it is the one place that lists the kernel modules. Importing it compiles nothing.
"""

import importlib
import sys
import time

#: the kernel modules of the project, each with a `warm_up()` of its own (slvs_sim's
#: renderer kernels too: named, not imported, so slvs_phase does not depend on slvs_sim)
KERNEL_MODULES = ('slvs_phase.decode_kernels', 'slvs_phase.extraction_kernels',
                  'slvs_sim.render_kernels')


def warm_up(modules=KERNEL_MODULES, log=None):
    """Call the warm-up function of every kernel module.

    Parameters
    ----------
    modules : sequence of str
        Module names (default: all of `KERNEL_MODULES`).
    log : callable, optional
        Called with one line per module (name and seconds taken).

    Raises
    ------
    ImportError
        A module (or numba) cannot be imported.
    """
    for name in modules:
        t0 = time.perf_counter()
        importlib.import_module(name).warm_up()
        if log is not None:
            log(f'{name}: {time.perf_counter() - t0:.1f} s')


def main():
    """Warm up every kernel module, printing the time each took; exit 1 on failure."""
    try:
        warm_up(log=lambda line: print(f'[warm-up] {line}', file=sys.stderr))
    except ImportError as e:
        print(f'warm-up: {e}', file=sys.stderr)
        return 1
    return 0


if __name__ == '__main__':
    sys.exit(main())
