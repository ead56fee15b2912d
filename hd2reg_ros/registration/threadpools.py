"""numpy's BLAS held at one thread for the hd2reg backend, process-wide (like torch's ``registration.threads``).

numpy's OpenBLAS (pthreads) leaves its worker threads spinning for a while after every matrix product; on a
machine with few cores they take the cores from the C++ stages that follow (small_gicp's covariances and GICP,
Open3D's searches), which then run about 2x slower. On the 17 held-out KITTI-protocol pairs of
``scripts/bench_registration.py --stages`` (2 cores) an A/B in one process (a throwaway script alternating pairs
with and without the limit) gave refine 68 -> 36 ms and a pair 442 -> 404 ms, every other stage unchanged (the
FPFH baseline, which does little BLAS, unchanged too); docs/PERFORMANCE.md has the stage table with it.
The products the pipeline does in numpy (F^H nearest neighbours, RANSAC scoring, 3x3 SVDs) are small enough for
one thread.

threadpoolctl is the maintained way to change a loaded BLAS's thread count at run time (an environment variable
only works before numpy is imported). The limit is not undone after a registration: OpenBLAS ignores a count
raised again from another thread than the one that lowered it (measured with its 0.3.31 here), so a per-call
limit and restore would, with the node's worker and the tracker's thread registering, leave the count to
whichever thread ran last. The process's other numpy work runs on one BLAS thread from the first registration on.
"""

from __future__ import annotations

from functools import lru_cache


@lru_cache(maxsize=1)
def _controller():
    from threadpoolctl import ThreadpoolController

    # The loaded libraries are inspected once (numpy's OpenBLAS is loaded before any registration). Only the BLAS
    # ones are kept: torch's OpenMP pool follows ``registration.threads``.
    return ThreadpoolController().select(user_api="blas")


def limit_blas_threads() -> None:
    """Every BLAS loaded at the first call (numpy's) runs on one thread from now on; OpenMP pools are untouched.
    Cheap to repeat (one ``openblas_set_num_threads`` per library)."""
    _controller().limit(limits=1)
