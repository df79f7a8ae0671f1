"""Sparse direct solves of the stiffness: MKL PARDISO through ctypes, SciPy's SuperLU as the fallback.

Two operations are needed: a factorisation reused for every frame's field recovery, and the Schur
complement of the stiffness onto a set of surface DOFs (the contact tiles' condensation). PARDISO computes
the Schur complement directly from a partial factorisation (seconds, where solving for every column would
take minutes). Without PARDISO (pypardiso missing, MKL not loadable) both fall back to SuperLU: slower, same
numbers to round-off.
"""
from __future__ import annotations

import ctypes
import os

# Frames must be bit-identical run to run. MKL (PARDISO) otherwise picks its thread count and code path
# at run time, by load and CPU, and reorders its sums; fix both before pypardiso loads MKL. PARDISO runs in
# its conditional-numerical-reproducibility mode (iparm[33]), whose results still depend on how many threads
# it runs on: its two-level factorisation splits the work by thread (a solve on 1 thread and on 2 differ in
# the last bits). So PARDISO always runs on PARDISO_THREADS, whatever MKL_NUM_THREADS gives the rest of MKL
# (a dataset worker's one CPU): the same frames on any worker layout. Two threads halve a tile's Schur
# complement (10.3 -> 5.9 s on the default mesh, 2 cores) and a field recovery's solve.
PARDISO_THREADS = 2
os.environ.setdefault("MKL_NUM_THREADS", str(PARDISO_THREADS))
os.environ.setdefault("MKL_DYNAMIC", "FALSE")
os.environ.setdefault("MKL_CBWR", "COMPATIBLE")
# PARDISO's OpenMP threads otherwise spin for 200 ms after each parallel region, on the core the node's
# imaging stage (numba, TBB threads) needs next: the coarse-mesh node served 22.9 images/s with them
# spinning (median of four 15 s runs) against 25.6 with them asleep at once (six runs; 25.9 with the
# sequential solves before), and the solve is no slower.
os.environ.setdefault("KMP_BLOCKTIME", "0")
_MKL_DOMAIN_PARDISO = 4  # mkl.h's MKL_DOMAIN_PARDISO

import numpy as np  # noqa: E402
import scipy.linalg  # noqa: E402
import scipy.sparse as sp  # noqa: E402
import scipy.sparse.linalg as spla  # noqa: E402


def _pardiso_library():
    try:
        import pypardiso
        solver = pypardiso.PyPardisoSolver(mtype=2)
    except Exception:  # pypardiso missing or MKL not loadable: SciPy fallback
        return None
    # MKL returns 1 where it took the setting; on any other thread count the frames would differ in their
    # last bits from another process's, so refuse rather than run.
    if solver.libmkl.MKL_Domain_Set_Num_Threads(ctypes.c_int(PARDISO_THREADS),
                                                ctypes.c_int(_MKL_DOMAIN_PARDISO)) != 1:
        raise RuntimeError(f"MKL refused to run PARDISO on {PARDISO_THREADS} threads "
                           "(MKL_Domain_Set_Num_Threads): frames would not be bit-identical across processes")
    return solver._mkl_pardiso, solver._pt_type


_PARDISO = _pardiso_library()


def backend() -> str:
    return "pardiso" if _PARDISO is not None else "superlu"


class _Pardiso:
    """Thin ctypes handle on MKL PARDISO for a symmetric matrix, positive definite or (`definite` False)
    indefinite, given as its upper triangle (CSR). PARDISO reads the arrays again in every phase, so the
    handle keeps them: the caller's own where their dtype already fits (no copies), so the caller may drop
    its matrix."""

    def __init__(self, upper: sp.csr_matrix, schur_size: int = 0, single_precision: bool = False,
                 definite: bool = True):
        if schur_size and single_precision:  # the Schur complement is returned in double, and condenses tiles
            raise ValueError("a Schur complement is computed in double precision only")
        self.matrix_type = 2 if definite else -2  # real symmetric: positive definite, or indefinite
        self._call_fn, pt_type = _PARDISO
        self.pt = np.zeros(64, dtype=pt_type[1])
        self._pt_ctype = pt_type[0]
        self.iparm = np.zeros(64, dtype=np.int32)
        self.iparm[0] = 1  # the values below replace the defaults
        self.iparm[1] = 2  # METIS nested dissection (serial: the same ordering every run)
        self.iparm[9] = 8  # pivot perturbation 1e-8
        self.iparm[33] = PARDISO_THREADS  # reproducible (CNR) with this many threads
        self.iparm[34] = 1  # zero-based indices
        self.dtype = np.float32 if single_precision else np.float64
        self.iparm[27] = int(single_precision)  # factor, right-hand side and solution in single precision
        # Two-level factorisation: its solves run on both threads where the classic one's are sequential,
        # which halves a field recovery's solve on 2 cores (71.5 -> 33.8 ms, the default mesh in single
        # precision); a contact tile's condensation is 13 % faster with it too (14.3 -> 12.4 s). As
        # reproducible run to run (CNR, iparm[33]) on PARDISO_THREADS.
        self.iparm[23] = 1
        upper.sort_indices()
        self.n = upper.shape[0]
        self.indptr = upper.indptr.astype(np.int32, copy=False)
        self.indices = upper.indices.astype(np.int32, copy=False)
        self.data = np.ascontiguousarray(upper.data, dtype=self.dtype)
        self.perm = np.zeros(self.n, dtype=np.int32)
        self.schur = None
        if schur_size:
            self.iparm[35] = 1  # Schur complement of the last `schur_size` rows, returned dense
            self.perm[self.n - schur_size:] = 1
            out = np.zeros(schur_size * schur_size)
            self._call(12, np.zeros(self.n), out)
            self.schur = out.reshape(schur_size, schur_size)
        else:
            self._call(12, np.zeros(self.n, self.dtype), np.zeros(self.n, self.dtype))

    def _call(self, phase: int, rhs: np.ndarray, out: np.ndarray, nrhs: int = 1):
        error = ctypes.c_int32(0)
        int_p, double_p = ctypes.POINTER(ctypes.c_int32), ctypes.POINTER(ctypes.c_double)
        one = ctypes.c_int32(1)
        self._call_fn(self.pt.ctypes.data_as(ctypes.POINTER(self._pt_ctype)), ctypes.byref(one),
                      ctypes.byref(one), ctypes.byref(ctypes.c_int32(self.matrix_type)),
                      ctypes.byref(ctypes.c_int32(phase)),
                      ctypes.byref(ctypes.c_int32(self.n)), self.data.ctypes.data_as(double_p),
                      self.indptr.ctypes.data_as(int_p), self.indices.ctypes.data_as(int_p),
                      self.perm.ctypes.data_as(int_p), ctypes.byref(ctypes.c_int32(nrhs)),
                      self.iparm.ctypes.data_as(int_p), ctypes.byref(ctypes.c_int32(0)),
                      rhs.ctypes.data_as(double_p), out.ctypes.data_as(double_p), ctypes.byref(error))
        if error.value != 0:
            raise RuntimeError(f"MKL PARDISO phase {phase} failed with error {error.value}")

    def solve(self, rhs: np.ndarray) -> np.ndarray:
        rhs = np.ascontiguousarray(rhs, dtype=self.dtype)
        out = np.zeros_like(rhs)
        self._call(33, rhs, out)
        return out.astype(np.float64, copy=False)

    def __del__(self):
        try:
            self._call(-1, np.zeros(1), np.zeros(1))
        except Exception:
            pass


class Factorisation:
    """A factorised symmetric positive definite matrix: `solve(rhs)`.

    `single_precision`: the factor in 32-bit floats (about 3e-5 relative error on the default mesh): for a
    caller that checks its residual or only preconditions (`Mechanics.recovery_factor`)."""

    def __init__(self, matrix: sp.csr_matrix, single_precision: bool = False):
        self.single_precision = single_precision and _PARDISO is not None
        if _PARDISO is not None:
            self._solver = _Pardiso(sp.triu(matrix, format="csr"), single_precision=single_precision)
            self.solve = self._solver.solve
        else:  # SuperLU in double: the fallback keeps one code path
            self.solve = spla.splu(matrix.tocsc()).solve


def schur_complement(matrix: sp.csr_matrix, order: np.ndarray, size: int, definite: bool = True) -> np.ndarray:
    """S = K_BB - K_BI K_II^-1 K_IB of K = matrix[order][:, order], B its last `size` rows/columns (dense,
    size x size); rows of `matrix` not in `order` are dropped. `definite`: K is positive definite, else
    symmetric indefinite with K_II non-singular. Only K's upper triangle is kept while PARDISO factorises
    (the peak memory of a near-incompressible tile: 0.25 GB less than holding K whole)."""
    if _PARDISO is not None:
        return _Pardiso(sp.triu(matrix[order][:, order], format="csr"), schur_size=size, definite=definite).schur
    ordered = matrix[order][:, order].tocsr()
    n_interior = ordered.shape[0] - size
    k_ii = ordered[:n_interior, :n_interior].tocsc()
    k_ib = ordered[:n_interior, n_interior:].toarray()
    return ordered[n_interior:, n_interior:].toarray() - k_ib.T @ spla.splu(k_ii).solve(k_ib)


def spd_inverse(matrix: np.ndarray) -> np.ndarray:
    """Inverse of a dense symmetric positive definite matrix (Cholesky), exactly symmetric."""
    factor, info = scipy.linalg.lapack.dpotrf(matrix, lower=False, clean=False, overwrite_a=False)
    if info != 0:
        raise np.linalg.LinAlgError(f"Schur complement is not positive definite (dpotrf info {info})")
    inverse, info = scipy.linalg.lapack.dpotri(factor, lower=False, overwrite_c=True)
    if info != 0:
        raise np.linalg.LinAlgError(f"dpotri info {info}")
    return np.triu(inverse) + np.triu(inverse, 1).T
