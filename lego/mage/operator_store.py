"""The operators' value type and their two caches: an in-memory LRU and ``<key>.npz`` files on disk.

The disk cache is bounded too: at most ``LEGO_CACHE_MB`` megabytes (default
:data:`DEFAULT_DISK_CACHE_MB`; 0 turns the disk cache off). Reading a file marks it used; after
each write the least recently used files go until the folder fits. A surface whose file would take
more than a quarter of the limit (a one-off big scan) is not written at all, so it does not empty
the cache of the surfaces that come back (the template, the training pool).

A cache file is only used when it is what this module wrote: ``np.savez``'s stored members of the
sizes they declare, the arrays' checksum, sparse structures in range (torch later builds sparse
tensors from them without checking, and an index out of range would crash the process), and
operators that are valid by construction. Anything else is ignored, so the operators are recomputed
and the file rewritten.
"""

from __future__ import annotations

import collections
import hashlib
import os
import threading
import warnings
import zipfile
import zlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import scipy.sparse as sp
import torch

from lego.utils import archive_problem, atomic_path

__all__ = ["OPERATOR_VERSION", "DEFAULT_DISK_CACHE_MB", "disk_cache_limit", "SurfaceOperators", "TorchOperators", "default_cache_dir", "clear_operator_cache", "memory_get",
           "memory_put", "disk_load", "disk_save", "frozen_operators"]

#: Part of every cache key: bump it whenever the operators' definition changes.
OPERATOR_VERSION = "lego-mage-operators-2"  # 2: files carry a checksum of their arrays


#: The disk cache's size limit without ``LEGO_CACHE_MB``, in megabytes (2**20 bytes).
DEFAULT_DISK_CACHE_MB = 1024

#: The in-memory LRU holds at most this many surfaces and this many bytes.
_MEMORY_ENTRIES = 16
_MEMORY_BYTES = 512 * 2**20


class _Sized:
    """``n_verts`` and ``k`` of an operator set with ``mass (N,)`` and ``evals (k,)``."""

    @property
    def n_verts(self) -> int:
        return int(self.mass.shape[0])

    @property
    def k(self) -> int:
        return int(self.evals.shape[0])


@dataclass(frozen=True)
class SurfaceOperators(_Sized):
    """The geometry-only operators of one surface (numpy / scipy, float64).

    Attributes:
        mass: ``(N,)`` lumped vertex areas, m^2 (all > 0).
        L: ``(N, N)`` CSR cotangent Laplacian, weak form, PSD, dimensionless.
        evals: ``(k,)`` ascending eigenvalues of ``L phi = lambda M phi``, 1/m^2, >= 0.
        evecs: ``(N, k)`` M-orthonormal eigenvectors, 1/m.
        grad_x, grad_y: ``(N, N)`` CSR; ``grad_x @ f`` is the gradient of the
            per-vertex field ``f`` along each vertex's ``frames[:, 0]``, 1/m.
        frames: ``(N, 3, 3)`` rows ``(x axis, y axis, normal)``, orthonormal, right-handed.
        key: the content hash the caches file it under.

    Instances served from the cache are shared: the dense arrays are read-only,
    and the sparse matrices must not be modified in place either.
    """

    mass: np.ndarray
    L: sp.csr_matrix
    evals: np.ndarray
    evecs: np.ndarray
    grad_x: sp.csr_matrix
    grad_y: sp.csr_matrix
    frames: np.ndarray
    key: str

    @property
    def nbytes(self) -> int:
        dense = self.mass.nbytes + self.evals.nbytes + self.evecs.nbytes + self.frames.nbytes
        return dense + sum(m.data.nbytes + m.indices.nbytes + m.indptr.nbytes
                           for m in (self.L, self.grad_x, self.grad_y))

    def to_torch(self, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> TorchOperators:
        """Copies as torch tensors for the layers (see :class:`TorchOperators`)."""

        def dense(a: np.ndarray) -> torch.Tensor:
            return torch.tensor(a, dtype=dtype, device=device)  # copies: the cached arrays are read-only

        grad = sp.csr_matrix(sp.vstack([self.grad_x, self.grad_y]))
        return TorchOperators(mass=dense(self.mass), L=_torch_csr(self.L, dtype, device), evals=dense(self.evals),
                              evecs=dense(self.evecs), grad=_torch_csr(grad, dtype, device),
                              grad_t=_torch_csr(sp.csr_matrix(grad.T), dtype, device), frames=dense(self.frames))


def _torch_csr(m: sp.csr_matrix, dtype: torch.dtype, device: torch.device | str | None) -> torch.Tensor:
    # CSR, not COO: CSR @ dense was 6x faster on one CPU thread (5k vertices, 32 channels).
    with warnings.catch_warnings():
        warnings.filterwarnings("ignore", message="Sparse CSR tensor support is in beta")
        return torch.sparse_csr_tensor(
            torch.from_numpy(m.indptr.astype(np.int64)), torch.from_numpy(m.indices.astype(np.int64)),
            torch.tensor(m.data, dtype=dtype), m.shape, device=device, check_invariants=False)


@dataclass(frozen=True)
class TorchOperators(_Sized):
    """:class:`SurfaceOperators` as torch tensors on one device, what the layers take.

    ``mass (N,)``, ``evals (k,)``, ``evecs (N, k)`` and ``frames (N, 3, 3)`` as
    in :class:`SurfaceOperators`; ``L (N, N)`` a sparse CSR tensor; ``grad``
    the CSR ``(2N, N)`` stack ``[grad_x; grad_y]`` and ``grad_t`` its
    ``(N, 2N)`` transpose, kept so that backpropagating through the gradient
    is one more CSR product (torch's own CSR backward sorts the matrix on every
    call). Build with :meth:`SurfaceOperators.to_torch`.
    """

    mass: torch.Tensor
    L: torch.Tensor
    evals: torch.Tensor
    evecs: torch.Tensor
    grad: torch.Tensor
    grad_t: torch.Tensor
    frames: torch.Tensor

    def to(self, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> TorchOperators:
        """The same operators on another device and/or float dtype."""
        return TorchOperators(**{name: getattr(self, name).to(device=device, dtype=dtype)
                                 for name in ("mass", "L", "evals", "evecs", "grad", "grad_t", "frames")})


def frozen_operators(ops: SurfaceOperators) -> SurfaceOperators:
    for a in (ops.mass, ops.evals, ops.evecs, ops.frames):
        a.flags.writeable = False
    return ops


_MEMORY: collections.OrderedDict[str, SurfaceOperators] = collections.OrderedDict()
_MEMORY_LOCK = threading.Lock()
_SPARSE = ("L", "grad_x", "grad_y")
_DENSE = ("mass", "evals", "evecs", "frames")


def default_cache_dir() -> Path:
    """``$LEGO_CACHE/operators`` if ``LEGO_CACHE`` is set, else ``~/.cache/lego/operators``."""
    root = os.environ.get("LEGO_CACHE", "").strip()
    return (Path(root).expanduser() if root else Path.home() / ".cache" / "lego") / "operators"


def clear_operator_cache() -> None:
    """Empty the in-memory cache (the disk cache is left alone)."""
    with _MEMORY_LOCK:
        _MEMORY.clear()


def memory_get(key: str) -> SurfaceOperators | None:
    with _MEMORY_LOCK:
        ops = _MEMORY.get(key)
        if ops is not None:
            _MEMORY.move_to_end(key)
        return ops


def memory_put(ops: SurfaceOperators) -> None:
    with _MEMORY_LOCK:
        _MEMORY[ops.key] = ops
        _MEMORY.move_to_end(ops.key)
        while len(_MEMORY) > 1 and (len(_MEMORY) > _MEMORY_ENTRIES
                                    or sum(o.nbytes for o in _MEMORY.values()) > _MEMORY_BYTES):
            _MEMORY.popitem(last=False)


def _arrays(ops: SurfaceOperators) -> dict[str, np.ndarray]:
    """Every array of the operators by its cache-file name, in a fixed order."""
    arrays = {name: getattr(ops, name) for name in _DENSE}
    for name in _SPARSE:
        m = getattr(ops, name)
        arrays.update({f"{name}_data": m.data, f"{name}_indices": m.indices, f"{name}_indptr": m.indptr})
    return arrays


def _checksum(arrays: dict[str, np.ndarray]) -> str:
    """SHA-256 of the arrays' names, dtypes, shapes and bytes: a file's own contents, not its input's hash."""
    h = hashlib.sha256()
    for name in sorted(arrays):
        a = np.ascontiguousarray(arrays[name])
        h.update(f"{name}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def disk_cache_limit() -> int:
    """The disk cache's limit in bytes: ``LEGO_CACHE_MB`` megabytes, or :data:`DEFAULT_DISK_CACHE_MB`.

    Raises:
        ValueError: ``LEGO_CACHE_MB`` is not a non-negative number.
    """
    text = os.environ.get("LEGO_CACHE_MB", "").strip()
    if not text:
        return DEFAULT_DISK_CACHE_MB * 2**20
    try:
        mb = float(text)
    except ValueError:
        mb = -1.0
    if not (0 <= mb < float("inf")):
        raise ValueError(f"LEGO_CACHE_MB must be a number of megabytes >= 0 (0: no disk cache), got {text!r}")
    return int(mb * 2**20)


def _evict(folder: Path, limit: int) -> None:
    """Delete the least recently used cache files until the folder's ``*.npz`` fit in ``limit`` bytes."""
    files = []
    for f in folder.glob("*.npz"):
        try:
            st = f.stat()
        except OSError:  # removed meanwhile (another process evicting)
            continue
        files.append((st.st_mtime, st.st_size, f))
    total = sum(size for _, size, _ in files)
    for _, size, f in sorted(files, key=lambda t: t[0]):
        if total <= limit:
            break
        try:
            f.unlink()
        except OSError:
            continue
        total -= size


def disk_save(path: Path, ops: SurfaceOperators) -> None:
    """Write ``ops`` to ``path`` within :func:`disk_cache_limit` (see the module docstring)."""
    limit = disk_cache_limit()
    if ops.nbytes > limit / 4:
        return
    arrays = _arrays(ops)
    try:
        with atomic_path(path) as tmp:
            np.savez(tmp, version=np.array(OPERATOR_VERSION), key=np.array(ops.key),
                     checksum=np.array(_checksum(arrays)), **arrays)
    except OSError as exc:  # a read-only or full cache folder only costs the next run a recompute
        warnings.warn(f"surface_operators: could not write the cache file {path}: {exc}", stacklevel=3)
        return
    _evict(path.parent, limit)


def _csr(data: np.ndarray, indices: np.ndarray, indptr: np.ndarray, n: int) -> sp.csr_matrix | None:
    """A CSR matrix from a file's arrays, or None unless their structure is valid: torch later builds
    sparse tensors from them without checking, and an index out of range crashes the process."""
    if (data.ndim != 1 or indices.ndim != 1 or indptr.shape != (n + 1,) or len(data) != len(indices)
            or data.dtype.kind != "f" or indices.dtype.kind not in "iu" or indptr.dtype.kind not in "iu"):
        return None
    if indptr[0] != 0 or indptr[-1] != len(indices) or np.any(np.diff(indptr) < 0):
        return None
    if len(indices) and (indices.min() < 0 or indices.max() >= n) or not np.isfinite(data).all():
        return None
    return sp.csr_matrix((data, indices, indptr), shape=(n, n))


def _plausible(dense: dict[str, np.ndarray], n: int, k: int) -> bool:
    """The dense arrays have their shapes and are what the operators are by construction: positive
    masses, ascending non-negative eigenvalues, M-normalized eigenvectors, orthonormal frames."""
    shapes = {"mass": (n,), "evals": (k,), "evecs": (n, k), "frames": (n, 3, 3)}
    if any(dense[name].shape != shape or not np.isfinite(dense[name]).all() for name, shape in shapes.items()):
        return False
    mass, evals, evecs, frames = (dense[name] for name in ("mass", "evals", "evecs", "frames"))
    if not (mass > 0).all() or np.any(np.diff(evals) < -1e-9 * max(1.0, abs(evals).max())):
        return False
    if evals[0] < -1e-6 * max(1.0, abs(evals).max()):
        return False
    if not np.allclose((mass[:, None] * evecs * evecs).sum(0), 1.0, atol=1e-4):
        return False
    return bool(np.allclose(frames @ frames.transpose(0, 2, 1), np.eye(3), atol=1e-6))


def disk_load(path: Path, key: str, n: int, k: int) -> SurfaceOperators | None:
    """The cached operators, or None (so they are recomputed) when the file is missing, corrupt, planted
    or not for this key: its members must be what ``np.savez`` writes (stored, of the sizes they declare),
    its arrays must match their checksum, and the operators must be valid."""
    if not path.is_file() or disk_cache_limit() == 0:
        return None
    if archive_problem(path):  # np.savez stores its members; nothing else is unpacked
        return None
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["version"]) != OPERATOR_VERSION or str(z["key"]) != key:
                return None
            arrays = {name: np.array(z[name]) for name in z.files if name not in ("version", "key", "checksum")}
            checksum = str(z["checksum"])
    except (OSError, ValueError, KeyError, EOFError, zipfile.BadZipFile, zlib.error):
        return None
    expected = set(_DENSE) | {f"{name}_{part}" for name in _SPARSE for part in ("data", "indices", "indptr")}
    if set(arrays) != expected or _checksum(arrays) != checksum:
        return None
    dense = {name: arrays[name].astype(np.float64, copy=False) for name in _DENSE}
    sparse = {name: _csr(arrays[f"{name}_data"], arrays[f"{name}_indices"], arrays[f"{name}_indptr"], n)
              for name in _SPARSE}
    if any(m is None for m in sparse.values()) or not _plausible(dense, n, k):
        return None
    try:  # used now: the last to be evicted
        os.utime(path)
    except OSError:
        pass
    return frozen_operators(SurfaceOperators(key=key, **dense, **sparse))
