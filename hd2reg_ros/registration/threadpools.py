"""numpy's BLAS kept to one thread while a registration runs.

numpy's OpenBLAS (pthreads) leaves its worker threads spinning for a while after every matrix product; on a
machine with few cores they take the cores from the C++ stages that follow (small_gicp's covariances and GICP,
Open3D's searches), which then run about 2x slower: on the 17 held-out KITTI-protocol pairs of
``scripts/bench_registration.py --stages`` (2 cores) the refine stage went 68 -> 36 ms and a pair 442 -> 404 ms
with one BLAS thread, every other stage unchanged (the FPFH baseline, which does little BLAS, unchanged too).
The products the pipeline does in numpy (F^H nearest neighbours, 3x3 SVDs) are small enough for one thread.

threadpoolctl is the maintained way to change a loaded BLAS's thread count at run time (an environment variable
only works before numpy is imported); the limit holds inside :func:`single_threaded_blas` (a block or a decorated
method) and the previous count comes back after it: numpy work outside a registration keeps its threads.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from functools import lru_cache


@lru_cache(maxsize=1)
def _controller():
    from threadpoolctl import ThreadpoolController

    # The loaded libraries are inspected once. Only the BLAS ones are kept: a limit restores, on exit, every library
    # of its controller, and restoring torch's OpenMP pool would undo ``registration.threads`` set inside.
    return ThreadpoolController().select(user_api="blas")


@contextlib.contextmanager
def single_threaded_blas() -> Iterator[None]:
    """Inside the block every loaded BLAS (numpy's, scipy's) runs on one thread; OpenMP pools are untouched."""
    with _controller().limit(limits=1):
        yield
