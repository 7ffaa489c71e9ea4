"""The compiled kernels of the statistics (remix_core.data.stats): one fused pass over a list
column's Arrow values in place, and the sample it starts from.

A module of their own so that importing the statistics (every stage that loads the fitted
normalizer does) does not import numba (~0.5 s, and scipy with it): it is imported, and the kernels
compiled or loaded from numba's on-disk cache, on the first statistics computed in a process.
"""

from __future__ import annotations

import numba
import numpy as np

_ROWS = 2048  # rows per block of the fused pass: the block stays in cache across its dims

# rows of the kernel's state arrays (one column per dim)
_CNT, _NAN, _ND, _LT, _EQ_LO, _GT, _EQ_HI = range(7)  # int64 (7, w): non-NaN, NaN, distinct values (<= 3), tails
_K, _T_LO, _T_HI, _S1, _S2, _MIN, _MAX, _V1, _V2 = range(9)  # float64 (9, w)


@numba.njit(nogil=True, cache=True)
def _sample_rows(rows: np.ndarray, keep: np.ndarray, picks: np.ndarray, pos: int, seen: int,
                 out: np.ndarray) -> tuple[int, int]:
    """Copy the kept rows of `rows` (n, w) whose train index (`seen` + their rank among the kept
    rows) is in the sorted `picks` into `out` (len(picks), w) from `pos` on; returns (pos, seen)
    after this chunk, so chunks are fed in turn."""
    n, w = rows.shape
    for i in range(n):
        if not keep[i]:
            continue
        while pos < picks.size and picks[pos] == seen:
            for j in range(w):
                out[pos, j] = rows[i, j]
            pos += 1
        seen += 1
    return pos, seen


@numba.njit(nogil=True, cache=True, fastmath={"nnan", "nsz"})
def _min_max(v: np.ndarray) -> tuple[float, float]:
    """min and max of NaN-free `v` (n,), n > 0, as SIMD min/max: the flags allow it (nnan: the
    caller passes no NaN; nsz: of a tie between -0.0 and 0.0 either may come back, they are equal)."""
    lo = v[0]
    hi = v[0]
    for x in v:
        lo = min(lo, x)
        hi = max(hi, x)
    return lo, hi


@numba.njit(nogil=True, cache=True, fastmath={"reassoc"})
def _accumulate(rows: np.ndarray, keep: np.ndarray, ints: np.ndarray, flts: np.ndarray,
                lo_buf: np.ndarray, hi_buf: np.ndarray) -> None:
    """One pass over the kept rows of `rows` (n, w), adding to the per-dim state `ints` (7, w) and
    `flts` (9, w) (carried from chunk to chunk): non-NaN and NaN counts, shifted sums
    s1 = sum(x-K), s2 = sum((x-K)^2) in float64, min/max, the first two distinct values (and
    whether a third shows), and the tails: the values strictly beyond the thresholds go into
    `lo_buf`/`hi_buf` (w, cap) while they fit (the count goes on past the capacity: overflow), the
    values equal to them are only counted.

    The rows are walked in blocks of `_ROWS`: a block's kept values of one dim are copied into a
    small contiguous buffer (with the tail gathering: rare, well-predicted branches), then the
    sums and counts run over it as SIMD loops (`reassoc` lets the float64 sums be split into
    lanes: float64 over at most a few million values, well inside the 1e-6 the stats need).
    """
    n, w = rows.shape
    cap_lo = lo_buf.shape[1]
    cap_hi = hi_buf.shape[1]
    idx = np.empty(_ROWS, np.int64)  # (B,) the block's kept rows
    tmp = np.empty(_ROWS, rows.dtype)  # (B,) one dim of them, contiguous
    for b in range(0, n, _ROWS):
        e = min(n, b + _ROWS)
        nk = 0
        for i in range(b, e):  # branch-free compaction of the kept row numbers
            idx[nk] = i
            nk += keep[i]
        if nk == 0:
            continue
        v = tmp[:nk]
        for j in range(w):
            t_lo = flts[_T_LO, j]
            t_hi = flts[_T_HI, j]
            c_lt = ints[_LT, j]
            c_gt = ints[_GT, j]
            for t in range(nk):
                x = rows[idx[t], j]
                tmp[t] = x
                if x < t_lo:
                    if c_lt < cap_lo:
                        lo_buf[j, c_lt] = x
                    c_lt += 1
                if x > t_hi:
                    if c_gt < cap_hi:
                        hi_buf[j, c_gt] = x
                    c_gt += 1
            ints[_LT, j] = c_lt
            ints[_GT, j] = c_gt
            k = flts[_K, j]
            s1 = 0.0
            s2 = 0.0
            nan = 0
            eq_lo = 0
            eq_hi = 0
            for x in v:  # SIMD: reassociated sums, counts of compares
                d = np.float64(x) - k
                s1 += d
                s2 += d * d
                nan += x != x
                eq_lo += x == t_lo  # ties (a gripper's 0/1) are counted, not gathered
                eq_hi += x == t_hi
            flts[_S1, j] += s1
            flts[_S2, j] += s2
            ints[_CNT, j] += nk - nan
            ints[_NAN, j] += nan
            ints[_EQ_LO, j] += eq_lo
            ints[_EQ_HI, j] += eq_hi
            if nan == 0:
                lo, hi = _min_max(v)
            else:  # NaN takes no part in min/max
                lo = np.inf
                hi = -np.inf
                for x in v:
                    if x < lo:
                        lo = x
                    if x > hi:
                        hi = x
            if lo < flts[_MIN, j]:
                flts[_MIN, j] = lo
            if hi > flts[_MAX, j]:
                flts[_MAX, j] = hi
            nd = ints[_ND, j]
            if nd < 3:  # the first distinct non-NaN values (v1, v2 start as NaN), up to a third
                v1 = flts[_V1, j]
                v2 = flts[_V2, j]
                if nd == 2:  # a gripper stays here: one SIMD count per block
                    new = 0
                    for x in v:
                        new += (x == x) & (x != v1) & (x != v2)
                    if new:
                        nd = 3
                else:
                    for x in v:
                        if x == x and x != v1 and x != v2:
                            if nd == 0:
                                v1 = x
                            elif nd == 1:
                                v2 = x
                            nd += 1
                            if nd == 3:
                                break
                ints[_ND, j] = nd
                flts[_V1, j] = v1
                flts[_V2, j] = v2
