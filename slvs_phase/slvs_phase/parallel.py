"""One lock for every numba `parallel=True` launch in a process.

numba's default threading layer (workqueue) aborts the process when two Python threads
launch parallel kernels at the same time. The decoder and the feature extractor share a
process when the graph is composed, so every parallel kernel call in slvs_phase (and in
any package that shares its processes) is made under `PARALLEL_LOCK`. Kernels compiled with
nogil=True release the GIL while they run, so other Python threads (executors) go on.
"""

import threading

#: held around every parallel numba kernel launch (re-entrant: helpers may nest)
PARALLEL_LOCK = threading.RLock()
