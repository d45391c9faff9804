"""Batched solves of block-tridiagonal systems: block LU (Thomas) and block cyclic reduction.

The system has diagonal blocks ``D_k`` (k = 0..n-1), sub-diagonal blocks ``lower[k]`` = block
(k+1, k) and super-diagonal blocks ``upper[k]`` = block (k, k+1) (``lower[k]ᵀ`` by default: the
symmetric case of a KKT matrix ordered by stage). Both methods cost O(n b³):

- ``"thomas"``: block LU without pivoting across blocks, a forward sweep and a back sweep of n
  steps each; the cheapest on a CPU.
- ``"cyclic"``: odd-even block cyclic reduction (Gander & Golub 1997): each of the log₂ n levels
  eliminates every other unknown in one batched call, so the sequential depth is O(log n) — the
  choice for a GPU.

Neither pivots between blocks, so a symmetric indefinite matrix can meet a singular pivot block;
that batch element then comes back non-finite (the others are unaffected).
``shift`` regularises such a matrix to quasi-definite (add +δ on primal and -δ on dual entries of
the diagonal) and ``refine`` runs iterative refinement against the unshifted matrix.

``coupling`` says that the off-diagonal blocks are zero outside one sub-block: a KKT matrix ordered
by stage as ``(v_k, μ_k)`` couples stage k to stage k-1 only through ``∂E_k/∂v_{k-1}`` (rows μ_k,
columns v_{k-1}). Thomas then solves for and updates that sub-block alone: ``S_k⁻¹ U_k`` needs b/2
right-hand sides instead of b, and the Schur update touches a quarter of ``S_{k+1}``.
"""

from __future__ import annotations

import torch

__all__ = ["SOLVE_METHODS", "block_tridiag_solve", "block_tridiag_matmul"]

SOLVE_METHODS = ("auto", "thomas", "cyclic")


def block_tridiag_solve(
    diag: torch.Tensor,
    lower: torch.Tensor,
    rhs: torch.Tensor,
    upper: torch.Tensor | None = None,
    method: str = "auto",
    shift: torch.Tensor | None = None,
    refine: int = 0,
    coupling: tuple[slice, slice] | None = None,
) -> torch.Tensor:
    """Solve ``A x = rhs`` for block-tridiagonal ``A``, batched over leading dimensions.

    Args:
        diag: ``(..., n, b, b)`` diagonal blocks.
        lower: ``(..., n-1, b, b)`` with ``lower[k]`` the block (k+1, k).
        rhs: ``(..., n, b)`` or ``(..., n, b, m)``.
        upper: ``(..., n-1, b, b)`` with ``upper[k]`` the block (k, k+1); defaults to ``lower[k]ᵀ``.
        method: ``"thomas"``, ``"cyclic"`` or ``"auto"`` (cyclic on CUDA, Thomas elsewhere).
        shift: optional ``(..., n, b)`` added to the diagonal before factorising (quasi-definite
            regularisation, e.g. ``+δ`` on primal and ``-δ`` on dual entries).
        refine: iterative-refinement steps against the unshifted matrix (>= 0).
        coupling: ``(rows, cols)`` slices of a block such that every ``lower[k]`` is zero outside
            ``[rows, cols]`` and every ``upper[k]`` outside ``[cols, rows]`` (see the module notes;
            used by ``"thomas"``, a promise about zeros that is not checked).

    Returns:
        ``x`` shaped like ``rhs``.

    Raises:
        ValueError: for inconsistent shapes, an unknown method or a negative ``refine``.

    Example:
        >>> import torch
        >>> n, b = 5, 2
        >>> diag = 4 * torch.eye(b, dtype=torch.float64).repeat(n, 1, 1)
        >>> lower = -torch.eye(b, dtype=torch.float64).repeat(n - 1, 1, 1)
        >>> x = torch.randn(n, b, dtype=torch.float64)
        >>> rhs = block_tridiag_matmul(diag, lower, x)
        >>> torch.allclose(block_tridiag_solve(diag, lower, rhs, method="cyclic"), x)
        True
    """
    upper, vector = _check(diag, lower, rhs, upper, method, shift, refine, coupling)
    f = rhs[..., None] if vector else rhs
    shifted = diag if shift is None else diag + torch.diag_embed(shift)
    if method == "cyclic" or (method == "auto" and diag.is_cuda):
        solve = _cyclic(shifted, lower, upper)
    else:
        solve = _thomas(shifted, lower, upper, *(coupling or (slice(None), slice(None))))
    x = solve(f)
    for _ in range(refine):  # against the unshifted matrix, reusing the factorisation
        x = x + solve(f - block_tridiag_matmul(diag, lower, x, upper))
    return x[..., 0] if vector else x


def block_tridiag_matmul(diag, lower, x, upper=None) -> torch.Tensor:
    """``A x`` for block-tridiagonal ``A`` (same conventions as :func:`block_tridiag_solve`)."""
    vector = x.ndim == diag.ndim - 1
    v = x[..., None] if vector else x
    if upper is None:
        upper = lower.transpose(-1, -2)
    out = diag @ v
    if diag.shape[-3] > 1:
        out = out.clone()
        out[..., 1:, :, :] += lower @ v[..., :-1, :, :]
        out[..., :-1, :, :] += upper @ v[..., 1:, :, :]
    return out[..., 0] if vector else out


def _check(diag, lower, rhs, upper, method, shift, refine, coupling):
    if coupling is not None and not (isinstance(coupling, tuple) and len(coupling) == 2
                                     and all(isinstance(c, slice) for c in coupling)):
        raise ValueError(f"coupling must be a (rows, cols) pair of slices or None, got {coupling!r}")
    if method not in SOLVE_METHODS:
        raise ValueError(f"method must be one of {SOLVE_METHODS}, got {method!r}")
    if not isinstance(refine, int) or refine < 0:
        raise ValueError(f"refine must be an integer >= 0, got {refine!r}")
    if diag.ndim < 3 or diag.shape[-1] != diag.shape[-2]:
        raise ValueError(f"diag must have shape (..., n, b, b), got {tuple(diag.shape)}")
    *batch, n, b, _ = diag.shape
    want = (*batch, max(n - 1, 0), b, b)
    if tuple(lower.shape) != want:
        raise ValueError(f"lower must have shape {want} for diag {tuple(diag.shape)}, got {tuple(lower.shape)}")
    if upper is None:
        upper = lower.transpose(-1, -2)
    elif tuple(upper.shape) != want:
        raise ValueError(f"upper must have shape {want} for diag {tuple(diag.shape)}, got {tuple(upper.shape)}")
    vector = tuple(rhs.shape) == (*batch, n, b)
    if not vector and not (rhs.ndim == diag.ndim and tuple(rhs.shape[:-1]) == (*batch, n, b)):
        raise ValueError(f"rhs must have shape {(*batch, n, b)} or {(*batch, n, b, 'm')}, got {tuple(rhs.shape)}")
    if shift is not None and tuple(shift.shape) != (*batch, n, b):
        raise ValueError(f"shift must have shape {(*batch, n, b)}, got {tuple(shift.shape)}")
    return upper, vector


def _lu(a):
    """LU factors without error checks: a singular pivot block gives non-finite results for its
    batch element instead of failing the whole batch."""
    lu, pivots, _ = torch.linalg.lu_factor_ex(a)
    return lu, pivots


def _column_major(a: torch.Tensor) -> torch.Tensor:
    """``a`` with each matrix stored column by column, as LAPACK wants its right-hand sides
    (measured 3× faster ``lu_solve`` for 384 systems of size 46 with 23 right-hand sides)."""
    return a.mT.contiguous().mT


def _thomas(diag, lower, upper, rows: slice, cols: slice):
    """Block LU: ``S_0 = D_0``, ``S_k = D_k - L_{k-1} S_{k-1}⁻¹ U_{k-1}``; returns the two-sweep solve.

    Only the ``[rows, cols]`` part of ``L`` and the ``[cols, rows]`` part of ``U`` are used (the
    rest is zero), so ``W_k = S_k⁻¹ U_k`` is kept for the columns ``rows`` alone."""
    n = diag.shape[-3]
    low = lower[..., rows, cols]  # (..., n-1, r, c)
    factors = [_lu(diag[..., 0, :, :])]
    w = []  # S_k⁻¹ U_k[:, rows]
    for k in range(1, n):
        w.append(torch.linalg.lu_solve(*factors[-1], _column_major(upper[..., k - 1, :, rows])))
        s = diag[..., k, :, :].clone()
        s[..., rows, rows] -= low[..., k - 1, :, :] @ w[-1][..., cols, :]
        factors.append(_lu(s))

    def solve(f):
        g = [torch.linalg.lu_solve(*factors[0], _column_major(f[..., 0, :, :]))]
        for k in range(1, n):
            fk = f[..., k, :, :].clone()
            fk[..., rows, :] -= low[..., k - 1, :, :] @ g[-1][..., cols, :]
            g.append(torch.linalg.lu_solve(*factors[k], _column_major(fk)))
        x = [g[-1]]
        for k in range(n - 2, -1, -1):
            x.append(g[k] - w[k] @ x[-1][..., rows, :])
        return torch.stack(x[::-1], -3)

    return solve


def _cyclic(diag, lower, upper):
    """Odd-even reduction on a system padded to 2^m - 1 blocks (identity ghost blocks); returns the
    solve (each call reduces again: the reduction transforms the right-hand side with the blocks)."""
    n, b = diag.shape[-3], diag.shape[-1]
    size = 1
    while size < n:
        size = 2 * size + 1
    pad = size - n
    if pad:
        eye = torch.eye(b, dtype=diag.dtype, device=diag.device).expand(*diag.shape[:-3], pad, b, b)
        zeros = torch.zeros_like(eye)
        diag = torch.cat([diag, eye], -3)
        lower = torch.cat([lower, zeros], -3)
        upper = torch.cat([upper, zeros], -3)

    def solve(f):
        if pad:
            f = torch.cat([f, f.new_zeros(*f.shape[:-3], pad, *f.shape[-2:])], -3)
        return _reduce(diag, lower, upper, f)[..., :n, :, :]

    return solve


def _reduce(diag, lower, upper, f):
    """One level: eliminate the even unknowns, recurse on the odd ones, back-substitute."""
    n = diag.shape[-3]
    if n == 1:
        return torch.linalg.lu_solve(*_lu(diag), f)
    zero = torch.zeros_like(diag[..., :1, :, :])
    low = torch.cat([zero, lower], -3)  # low[i]: coupling of row i to x_{i-1} (0 for i = 0)
    up = torch.cat([upper, zero], -3)  # up[i]: coupling of row i to x_{i+1} (0 for i = n-1)
    even, odd = slice(0, n, 2), slice(1, n, 2)
    lu = _lu(diag[..., even, :, :])
    # D_e⁻¹ [L_e, U_e, f_e] for every even e at once
    m = f.shape[-1]
    sol = torch.linalg.lu_solve(*lu, torch.cat([low[..., even, :, :], up[..., even, :, :], f[..., even, :, :]], -1))
    b = diag.shape[-1]
    dl, du, df = sol[..., :b], sol[..., b:2 * b], sol[..., 2 * b:2 * b + m]
    lo, uo = low[..., odd, :, :], up[..., odd, :, :]
    # the arrays over even unknowns: odd i = 2j + 1 has its neighbours at even positions j and j + 1
    prev, nxt = slice(0, -1), slice(1, None)
    new_diag = diag[..., odd, :, :] - lo @ du[..., prev, :, :] - uo @ dl[..., nxt, :, :]
    new_f = f[..., odd, :, :] - lo @ df[..., prev, :, :] - uo @ df[..., nxt, :, :]
    coupling_prev = -lo @ dl[..., prev, :, :]  # to x_{i-2}
    coupling_next = -uo @ du[..., nxt, :, :]  # to x_{i+2}
    x_odd = _reduce(new_diag, coupling_prev[..., 1:, :, :], coupling_next[..., :-1, :, :], new_f)
    x = torch.zeros_like(f)
    x[..., odd, :, :] = x_odd
    x_left = torch.cat([torch.zeros_like(x_odd[..., :1, :, :]), x_odd], -3)  # x_{e-1} for each even e
    x_right = torch.cat([x_odd, torch.zeros_like(x_odd[..., :1, :, :])], -3)  # x_{e+1}
    x[..., even, :, :] = df - dl @ x_left - du @ x_right
    return x
