"""Compiled inner loops of the detector's hot path (Numba), one call per sample.

On this class of machine NumPy costs 1–3 µs per small-array operation and LAPACK's QR of a
7 × 6 matrix 4–7 µs of setup alone, more than the arithmetic. So the hot path fuses the
null-space basis (column-pivoted Householder QR of J_taskᵀ, the algorithm of LAPACK's
dgeqp3, written out for tiny matrices), the observer update and the index statistics into
one compiled call, together with the sequential statistics (CUSUM and matched-window GLR
on the whitened null-space coordinates). `tests/test_nullspace.py` checks the basis against SciPy's SVD-based
`scipy.linalg.null_space`, and `tests/test_detector.py` the observer against the NumPy
reference in `detector.observer`; `tests/test_sequential.py` the sequential statistics
against straightforward NumPy references.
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
            _reflect(V, beta[j], j, A, c)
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
            _reflect(V, beta[j], j, B, c)
    return B, rank, cond


@njit(cache=True, inline="always")
def _reflect(V, beta_j, j, M, c):  # pragma: no cover - compiled
    """M[:, c] ← H_j M[:, c], the Householder reflection H_j = I − β_j v_j v_jᵀ of the QR
    (v_j = V[j:, j], zero above row j)."""
    acc = 0.0
    for i in range(j, V.shape[0]):
        acc += V[i, j] * M[i, c]
    acc *= beta_j
    for i in range(j, V.shape[0]):
        M[i, c] -= acc * V[i, j]


@njit(cache=True)
def align_basis(basis, prev, prev_k):  # pragma: no cover - compiled
    """Orient `basis` (n, k) like the previous sample's (first prev_k columns of prev), in
    place, so that s = Bᵀ r stays continuous along a trajectory (the QR's frame is arbitrary):
    k = 1: a sign; k > 1: the rotation R = U Vᵀ of the SVD Bᵀ B_prev = U S Vᵀ (orthogonal
    Procrustes: B R is the basis of the same space closest to B_prev)."""
    n, k = basis.shape
    if k == 0 or k != prev_k:
        return
    if k == 1:
        acc = 0.0
        for i in range(n):
            acc += basis[i, 0] * prev[i, 0]
        if acc < 0.0:
            for i in range(n):
                basis[i, 0] = -basis[i, 0]
        return
    M = np.ascontiguousarray(basis.T) @ np.ascontiguousarray(prev[:, :k])
    U, _S, Vt = np.linalg.svd(M)
    basis[:, :] = basis @ (U @ Vt)


@njit(cache=True)
def sequential_restart(seq, ctr):  # pragma: no cover - compiled
    """Forget the sequential statistics' past (CUSUM sums and the window bank's history)."""
    seq[:, :] = 0.0
    ctr[0] = 0
    ctr[1] = 0


@njit(cache=True)
def sequential_update(z, k, seq, ctr, wins, drift, cap):  # pragma: no cover - compiled
    """Advance the sequential statistics by one sample of whitened coordinates z (≥ k,).

    seq (2 + L, n): rows 0 / 1 the upper / lower CUSUM sums per coordinate, rows 2.. a ring of
    L cumulative sums of z (L > max(wins)); ctr = [samples in the ring, head]. Per coordinate
    a, two-sided CUSUM  S⁺ ← min(cap, max(0, S⁺ + z_a − drift)),
    S⁻ ← min(cap, max(0, S⁻ − z_a − drift)); matched-window bank: for each window length
    w (samples), |Σ of the last m = min(w, available) z_a| / √m, i.e. the GLR of a mean shift
    lasting w samples (standard normal per window for white unit-variance z).
    Returns (max over a of max(S⁺, S⁻), max over windows and a of the window statistic).
    """
    cu = 0.0
    for a in range(k):
        sp = min(cap, max(0.0, seq[0, a] + z[a] - drift))
        sm = min(cap, max(0.0, seq[1, a] - z[a] - drift))
        seq[0, a] = sp
        seq[1, a] = sm
        cu = max(cu, sp, sm)
    L = seq.shape[0] - 2
    head = ctr[1]
    new = (head + 1) % L
    for a in range(k):
        seq[2 + new, a] = seq[2 + head, a] + z[a]
    count = min(ctr[0] + 1, L - 1)
    ctr[0] = count
    ctr[1] = new
    glr = 0.0
    for w in wins:
        m = min(w, count)
        old = (new - m + L) % L
        norm = 1.0 / np.sqrt(m)
        for a in range(k):
            glr = max(glr, abs(seq[2 + new, a] - seq[2 + old, a]) * norm)
    return cu, glr


@njit(cache=True)
def detector_step(M, C, g, J_task, q, dq, tau_m, h, init, prev, prev_k, rcond, state, params,
                  drift, cap, wins, seq, ctr, restart, out):  # pragma: no cover - compiled
    """One sample of the detector: null-space basis, observer step, index statistics.

    state (3, n) = observer z, beta, r, updated in place (see detector.observer); `init`
    restarts the observer at this sample. params (6, n) = gain K [1/s], σ² [Nm²], row
    thresholds [Nm], residual thresholds [Nm], AR(1) coefficients a of the noise of r, and
    the variance of its innovations σ_w² [Nm²]. prev (n, n) holds the last sample's basis in
    its first prev_k columns and receives this one's (aligned with it, see align_basis).
    out (3n,) receives r, N = B s and s = Bᵀ r (its first k entries).

    Sequential part: the innovation w = r − a ∘ r_prev (r_prev: the last sample's residual)
    projected, s_w = Bᵀ w, and whitened with the Cholesky factor L of Bᵀ diag(σ_w²) B,
    z = L⁻¹ s_w (k = 1: s_w / σ), feeds `sequential_update` (seq, ctr, wins, drift, cap);
    the statistics restart (`sequential_restart`) with the observer, when k changes, or when
    `restart` is set.
    Returns (k, score, max_i |N_i|/thr_rows_i, max_i |r_i|/thr_res_i, rank, cond, cusum, glr)
    with score² = sᵀ (Bᵀ diag(σ²) B)⁻¹ s; k = −1, and nothing changed, if q, q̇, τ_m or g
    holds NaN / inf or the observer's next state would (overflow).
    """
    n = dq.shape[0]
    for i in range(n):
        if not (np.isfinite(q[i]) and np.isfinite(dq[i]) and np.isfinite(tau_m[i])
                and np.isfinite(g[i])):
            return -1, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0
    K, sigma2, thr_rows, thr_res = params[0], params[1], params[2], params[3]
    ar, sigw2 = params[4], params[5]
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
            return -1, 0.0, 0.0, 0.0, 0, 0.0, 0.0, 0.0
    w = np.empty(n)  # the innovation of r, before r_old is overwritten
    for i in range(n):
        w[i] = 0.0 if init else r[i] - ar[i] * r_old[i]
    state[:, :] = new
    basis, rank, cond = null_basis_qr(J_task, rcond)
    k = basis.shape[1]
    align_basis(basis, prev, prev_k)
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
    zw = np.zeros(max(k, 1))
    if k == 1:
        var = 0.0
        varw = 0.0
        sw = 0.0
        for i in range(n):
            var += basis[i, 0] * basis[i, 0] * sigma2[i]
            varw += basis[i, 0] * basis[i, 0] * sigw2[i]
            sw += basis[i, 0] * w[i]
        score = abs(s[0]) / np.sqrt(var) if var > 0.0 else 0.0
        zw[0] = sw / np.sqrt(varw) if varw > 0.0 else 0.0
    elif k > 1:
        cov = np.zeros((k, k))
        covw = np.zeros((k, k))
        sw = np.zeros(k)
        for a in range(k):
            acc = 0.0
            for i in range(n):
                acc += basis[i, a] * w[i]
            sw[a] = acc
            for b in range(k):
                acc = 0.0
                accw = 0.0
                for i in range(n):
                    acc += basis[i, a] * basis[i, b] * sigma2[i]
                    accw += basis[i, a] * basis[i, b] * sigw2[i]
                cov[a, b] = acc
                covw[a, b] = accw
        score = np.sqrt(max(0.0, s @ np.linalg.solve(cov, s)))
        Lw = np.linalg.cholesky(covw)
        for a in range(k):  # forward substitution: zw = Lw⁻¹ sw
            acc = sw[a]
            for b in range(a):
                acc -= Lw[a, b] * zw[b]
            zw[a] = acc / Lw[a, a]
    if init or restart or k != prev_k:
        sequential_restart(seq, ctr)
    cu, glr = sequential_update(zw, k, seq, ctr, wins, drift, cap)
    return k, score, rows, res, rank, cond, cu, glr


@njit(cache=True)
def detector_run(Ms, Cs, gs, Js, q, dq, tau_m, t, max_gap, rcond, params, drift, cap, wins,
                 ring, stats):  # pragma: no cover - compiled
    """`detector_step` over a whole recording with its dynamics terms precomputed: Ms, Cs
    (T, n, n), gs (T, n), Js (T, m, n) task rows of J; q, dq, tau_m (T, n); t (T,) [s].
    Restarts exactly where `Detector.step` does (first sample, a gap, time going back);
    a sample the kernel rejects leaves NaN. stats (T, 5) receives score, the rows and
    residual ratios, cusum and glr. ring: the length L of the window bank's ring."""
    T, n = dq.shape
    state = np.zeros((3, n))
    prev = np.zeros((n, n))
    seq = np.zeros((2 + ring, n))
    ctr = np.zeros(2, np.int64)
    out = np.empty(3 * n)
    prev_k = 0
    initialized = False
    last = 0.0
    for k in range(T):
        h = 0.0
        init = not initialized
        if initialized:
            h = t[k] - last
            if not (0.0 < h <= max_gap):
                init = True
        kk, score, rows, res, _rank, _cond, cu, glr = detector_step(
            Ms[k], Cs[k], gs[k], Js[k], q[k], dq[k], tau_m[k], h, init, prev, prev_k, rcond,
            state, params, drift, cap, wins, seq, ctr, False, out)
        if kk < 0:
            stats[k, :] = np.nan
            continue
        prev_k = kk
        last = t[k]
        initialized = True
        stats[k, 0] = score
        stats[k, 1] = rows
        stats[k, 2] = res
        stats[k, 3] = cu
        stats[k, 4] = glr
