"""Compiled inner loops of the detector's hot path (Numba), one call per sample.

On this class of machine NumPy costs 1–3 µs per small-array operation and LAPACK's QR of a
7 × 6 matrix 4–7 µs of setup alone, more than the arithmetic. So the hot path fuses the
null-space basis (column-pivoted Householder QR of J_taskᵀ, the algorithm of LAPACK's
dgeqp3, written out for tiny matrices), the observer update and the index statistics into
one compiled call. `tests/test_nullspace.py` checks the basis against SciPy's SVD-based
`scipy.linalg.null_space`, and `tests/test_detector.py` the observer against the NumPy
reference in `detector.observer`.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def null_basis_qr(J_task, rcond):  # pragma: no cover - compiled
    """(basis (n, k), rank, cond) of the null space of J_task (m × n), m < n.

    Column-pivoted Householder QR of A = J_taskᵀ (n × m): A Π = Q R. Pivots whose |R_jj|
    fall below rcond · |R_00| count as lost rank; the null space of J_task is spanned by
    the last n − rank columns of Q. cond = |R_00| / |R_{m−1,m−1}| estimates the 2-norm
    condition number of J_task (inf when rank-deficient).
    """
    m, n = J_task.shape
    A = np.ascontiguousarray(J_task.T).copy()
    V = np.zeros((n, m))
    beta = np.zeros(m)
    diag = np.zeros(m)
    for j in range(m):
        best, p = -1.0, j
        for c in range(j, m):
            acc = 0.0
            for i in range(j, n):
                acc += A[i, c] * A[i, c]
            if acc > best:
                best, p = acc, c
        if p != j:
            for i in range(n):
                A[i, j], A[i, p] = A[i, p], A[i, j]
        norm = np.sqrt(best)
        alpha = -norm if A[j, j] >= 0.0 else norm
        vnorm2 = 0.0
        for i in range(j, n):
            V[i, j] = A[i, j]
        V[j, j] -= alpha
        for i in range(j, n):
            vnorm2 += V[i, j] * V[i, j]
        beta[j] = 2.0 / vnorm2 if vnorm2 > 0.0 else 0.0
        for c in range(j, m):
            acc = 0.0
            for i in range(j, n):
                acc += V[i, j] * A[i, c]
            acc *= beta[j]
            for i in range(j, n):
                A[i, c] -= acc * V[i, j]
        diag[j] = norm
    rank = 0
    if diag[0] > 0.0:
        for j in range(m):
            if diag[j] > rcond * diag[0]:
                rank += 1
    cond = diag[0] / diag[m - 1] if rank == m else np.inf
    k = n - rank
    B = np.zeros((n, k))
    for c in range(k):
        B[rank + c, c] = 1.0
    for j in range(m - 1, -1, -1):  # B ← H_j B, so that B = H_0 ⋯ H_{m−1} E = Q E
        if beta[j] == 0.0:
            continue
        for c in range(k):
            acc = 0.0
            for i in range(j, n):
                acc += V[i, j] * B[i, c]
            acc *= beta[j]
            for i in range(j, n):
                B[i, c] -= acc * V[i, j]
    return B, rank, cond


@njit(cache=True)
def detector_step(M, C, g, J_task, q, dq, tau_m, h, init, prev, prev_k, rcond, state, params,
                  out):  # pragma: no cover - compiled
    """One sample of the detector: null-space basis, observer step, index statistics.

    state (3, n) = observer z, beta, r, updated in place (see detector.observer); `init`
    restarts the observer at this sample. params (4, n) = gain K [1/s], σ² [Nm²], row
    thresholds [Nm], residual thresholds [Nm]. prev (n, n) holds the last sample's basis in
    its first prev_k columns and receives this one's: a one-dimensional basis is oriented like
    the previous one so that s stays continuous along a trajectory (the QR's sign is
    arbitrary). out (3n,) receives r, N = B s and s = Bᵀ r (its first k entries).
    Returns (k, score, max_i |N_i|/thr_rows_i, max_i |r_i|/thr_res_i, rank, cond) with
    score² = sᵀ (Bᵀ diag(σ²) B)⁻¹ s; k = −1, and nothing changed, if q, q̇, τ_m or g holds
    NaN / inf or the observer's next state would (overflow).
    """
    n = dq.shape[0]
    for i in range(n):
        if not (np.isfinite(q[i]) and np.isfinite(dq[i]) and np.isfinite(tau_m[i])
                and np.isfinite(g[i])):
            return -1, 0.0, 0.0, 0.0, 0, 0.0
    K, sigma2, thr_rows, thr_res = params[0], params[1], params[2], params[3]
    # the observer's next state, committed only if finite (finite inputs can still overflow)
    new = np.empty((3, n))
    z, beta, r = new[0], new[1], new[2]
    z_old, beta_old, r_old = state[0], state[1], state[2]
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += M[i, j] * dq[j]
        if init:
            z[i] = acc
            r[i] = 0.0
        else:
            z[i] = z_old[i] + h * (beta_old[i] + r_old[i])
            r[i] = K[i] * (acc - z[i])
    for i in range(n):
        acc = 0.0
        for j in range(n):
            acc += C[j, i] * dq[j]
        beta[i] = tau_m[i] + acc - g[i]
    for i in range(n):
        if not (np.isfinite(z[i]) and np.isfinite(beta[i]) and np.isfinite(r[i])):
            return -1, 0.0, 0.0, 0.0, 0, 0.0
    state[:, :] = new
    basis, rank, cond = null_basis_qr(J_task, rcond)
    k = basis.shape[1]
    if k == 1 and prev_k == 1:
        acc = 0.0
        for i in range(n):
            acc += basis[i, 0] * prev[i, 0]
        if acc < 0.0:
            for i in range(n):
                basis[i, 0] = -basis[i, 0]
    for i in range(n):
        for a in range(k):
            prev[i, a] = basis[i, a]
    s = out[2 * n:2 * n + k]
    for a in range(k):
        acc = 0.0
        for i in range(n):
            acc += basis[i, a] * r[i]
        s[a] = acc
    rows = 0.0
    res = 0.0
    for i in range(n):
        out[i] = r[i]
        acc = 0.0
        for a in range(k):
            acc += basis[i, a] * s[a]
        out[n + i] = acc
        rows = max(rows, abs(acc) / thr_rows[i])
        res = max(res, abs(r[i]) / thr_res[i])
    score = 0.0
    if k == 1:
        var = 0.0
        for i in range(n):
            var += basis[i, 0] * basis[i, 0] * sigma2[i]
        score = abs(s[0]) / np.sqrt(var) if var > 0.0 else 0.0
    elif k > 1:
        cov = np.zeros((k, k))
        for a in range(k):
            for b in range(k):
                acc = 0.0
                for i in range(n):
                    acc += basis[i, a] * basis[i, b] * sigma2[i]
                cov[a, b] = acc
        score = np.sqrt(max(0.0, s @ np.linalg.solve(cov, s)))
    return k, score, rows, res, rank, cond
