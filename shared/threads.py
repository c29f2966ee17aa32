"""One explicit thread budget per process, applied to every native thread pool it uses.

Several services share two cores here; pools sized to the machine each (OpenMP, OpenBLAS, OpenCV,
onnxruntime) oversubscribe it and run several times slower (PLATFORM.md). Call
`apply_thread_budget` first thing in a service's startup, and build onnxruntime sessions with
`ort_session_options`. The trainer sets ``torch.set_num_threads`` itself (torch is imported
nowhere else).
"""

from __future__ import annotations

import logging
import os
from typing import TYPE_CHECKING

import cv2

if TYPE_CHECKING:
    import onnxruntime

__all__ = ["THREAD_ENV_VARS", "apply_thread_budget", "ort_session_options"]

log = logging.getLogger(__name__)

# Read by the native libraries when they start their pools; also inherited by child processes.
THREAD_ENV_VARS = (
    "OMP_NUM_THREADS",
    "OPENBLAS_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMEXPR_NUM_THREADS",
    "VECLIB_MAXIMUM_THREADS",
)


def _check(n: int) -> int:
    if isinstance(n, bool) or not isinstance(n, int) or n < 1:
        raise ValueError(f"thread budget must be a positive integer, got {n!r}")
    return n


def apply_thread_budget(n: int) -> int:
    """Limit this process's native thread pools to `n` threads; returns `n`.

    The environment variables only reach libraries that have not started their pools yet (BLAS
    reads them when numpy first loads it), so call this before heavy work; OpenCV's pool is
    resized immediately.
    """
    _check(n)
    for var in THREAD_ENV_VARS:
        os.environ[var] = str(n)
    cv2.setNumThreads(n)
    blas = _limit_loaded_openblas(n)
    log.info("thread budget %d applied (OpenCV, OpenMP, BLAS%s)", n, f": {blas}" if blas else " by environment")
    return n


_OPENBLAS_SETTERS = ("scipy_openblas_set_num_threads64_", "scipy_openblas_set_num_threads",
                     "openblas_set_num_threads64_", "openblas_set_num_threads")


def _limit_loaded_openblas(n: int) -> str | None:
    """Resize numpy's OpenBLAS pool now (it started with one thread per core when numpy loaded,
    before any service could set the environment). Measured on two loaded cores: a (1.8M, 3) @
    (3, 3) float32 product took 4.1 s with the default two BLAS threads and 0.2 s with one, the same
    bits either way. Returns the library adjusted, None when there is none to adjust."""
    import ctypes
    import glob

    import numpy as np

    libs_dir = os.path.join(os.path.dirname(os.path.dirname(np.__file__)), "numpy.libs")
    for path in sorted(glob.glob(os.path.join(libs_dir, "*openblas*"))):
        try:
            lib = ctypes.CDLL(path)  # already loaded by numpy: this returns that same library
        except OSError:
            continue
        for name in _OPENBLAS_SETTERS:
            setter = getattr(lib, name, None)
            if setter is not None:
                setter(ctypes.c_int(n))
                return os.path.basename(path)
    return None


def ort_session_options(n: int) -> onnxruntime.SessionOptions:
    """onnxruntime session options that keep one session within `n` threads."""
    _check(n)
    # Imported here so that services without a model never load onnxruntime.
    import onnxruntime

    opts = onnxruntime.SessionOptions()
    opts.intra_op_num_threads = n
    opts.inter_op_num_threads = 1
    opts.execution_mode = onnxruntime.ExecutionMode.ORT_SEQUENTIAL
    # Spinning worker threads burn a shared core while they wait for work.
    opts.add_session_config_entry("session.intra_op.allow_spinning", "0")
    return opts
