"""Thread settings shared by the stages."""
from __future__ import annotations

from threadpoolctl import threadpool_limits


def one_blas_thread():
    """A context in which numpy's BLAS runs on one thread. The descriptor products of
    matching (a few hundred rows each) gain nothing from BLAS threads and lose up to 30x
    when the cores are busy (threads spin and wait on each other); and a product's last
    bit may depend on the BLAS thread count (OpenBLAS on some CPUs), so the retrieval's
    products run here too, to give the same candidates whatever the cores
    (tests/test_geometry.py, tests/test_index.py)."""
    return threadpool_limits(limits=1, user_api="blas")
