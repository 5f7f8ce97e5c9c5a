"""Compilation of the controller's equations (numba), and the few numpy results they must reproduce.

Every equation is compiled with :func:`jit`: numba's nopython mode, no fastmath (LLVM then neither
fuses a multiply and an add nor reorders a sum, so each expression rounds exactly as numpy's
elementwise operations did), numpy's error model (x / 0 is inf or nan as in numpy, not an
exception) and an on-disk cache.

The cache. numba keys a cached function on its own source file only: a compiled caller would keep
the old body of an edited callee in another module. Here every function of the package is keyed on
the hash of all of controller/*.py, so any edit recompiles the lot. The files go where numba's own
locators put them (NUMBA_CACHE_DIR if set, else __pycache__ beside the source, else the user's cache
directory); where none is writable the functions compile in memory each run, with a warning.

Where numpy's result is not the one libm gives, the functions below call numpy itself: on an AVX-512
machine numpy's float64 arctan2 and log1p are SVML's, which differ from libm's in the last bit for
about 7 % of inputs. Calling numpy keeps the compiled step bit-identical with the numpy one (and the
recorded trajectories) on any machine, at about 2 us per call (numba's object mode). Without
AVX-512 (NUMPY_MATH_IS_LIBM) numpy calls libm as the compiled code does, and they compile
natively: the choice is made when a function compiles, and numba keys its cache on the CPU's
features, so a cache is never shared between the two kinds of machine.
"""

from __future__ import annotations

import functools
import hashlib
import warnings
from pathlib import Path

import numba
import numpy as np
from numba.core import caching

__all__ = ["NUMPY_MATH_IS_LIBM", "jit", "numpy_arctan2", "numpy_log1p", "einsum_sum_of_squares"]

PACKAGE_DIR = Path(__file__).resolve().parent


def _cpu_features() -> dict:
    try:
        from numpy._core._multiarray_umath import __cpu_features__
    except ImportError:  # numpy 1.x
        from numpy.core._multiarray_umath import __cpu_features__
    return __cpu_features__


#: numpy's float64 arctan2 and log1p are libm's: numpy dispatches them to SVML on AVX-512 (SKX) CPUs only.
NUMPY_MATH_IS_LIBM = not _cpu_features().get("AVX512_SKX", False)


@functools.lru_cache(maxsize=1)
def _package_stamp() -> bytes:
    digest = hashlib.sha256()
    for path in sorted(PACKAGE_DIR.glob("*.py")):
        digest.update(path.name.encode() + b"\0" + path.read_bytes())
    return digest.digest()


class _PackageLocator(caching._CacheLocator):
    """numba's own locator for a function of this package, stamped with the whole package's source."""

    _INNER = (caching.UserProvidedCacheLocator, caching.InTreeCacheLocator, caching.UserWideCacheLocator)

    def __init__(self, inner):
        self._inner = inner

    def ensure_cache_path(self):
        self._inner.ensure_cache_path()

    def get_cache_path(self):
        return self._inner.get_cache_path()

    def get_disambiguator(self):
        return self._inner.get_disambiguator()

    def get_source_stamp(self):
        return _package_stamp()

    @classmethod
    def from_function(cls, py_func, py_file):
        if Path(py_file).resolve().parent != PACKAGE_DIR:
            return None
        for inner_class in cls._INNER:
            inner = inner_class.from_function(py_func, py_file)
            if inner is not None:
                return cls(inner)
        return None


if _PackageLocator not in caching.CacheImpl._locator_classes:
    caching.CacheImpl._locator_classes.insert(0, _PackageLocator)


_uncached: list[str] = []


def jit(func):
    """Compile `func` in nopython mode, cached on disk where a cache directory is writable."""
    options = dict(error_model="numpy")
    try:
        return numba.njit(cache=True, **options)(func)
    except RuntimeError as err:  # numba: "cannot cache function ...: no locator available"
        if not _uncached:  # once per process, not once per function
            warnings.warn(f"controller: {err}; the controller compiles in memory, about a minute in every "
                          "process: set NUMBA_CACHE_DIR to a writable directory to keep it", RuntimeWarning,
                          stacklevel=2)
        _uncached.append(func.__name__)
        return numba.njit(**options)(func)


@jit
def numpy_arctan2(y, x):
    """numpy's np.arctan2(y, x) of two 1-D arrays (see the module docstring)."""
    if NUMPY_MATH_IS_LIBM:
        return np.arctan2(y, x)
    with numba.objmode(out="float64[:]"):
        out = np.arctan2(y, x)
    return out


@jit
def numpy_log1p(x):
    """numpy's np.log1p(x) of a 1-D array (see the module docstring)."""
    if NUMPY_MATH_IS_LIBM:
        return np.log1p(x)
    with numba.objmode(out="float64[:]"):
        out = np.log1p(x)
    return out


@jit
def einsum_sum_of_squares(a):
    """sum of a[i, 0]^2 + a[i, 1]^2 over rows, rounded as numpy's np.einsum("ij,ij->", a, a).

    That einsum runs two SSE lanes, x in one and y in the other, through blocks of four rows
    taken last row first, then the remaining rows in order, and adds the two lanes at the end.
    """
    n = a.shape[0]
    x = 0.0
    y = 0.0
    i = 0
    while n - i >= 4:
        for k in range(i + 3, i - 1, -1):
            x = a[k, 0] * a[k, 0] + x
            y = a[k, 1] * a[k, 1] + y
        i += 4
    for k in range(i, n):
        x = a[k, 0] * a[k, 0] + x
        y = a[k, 1] * a[k, 1] + y
    return x + y
