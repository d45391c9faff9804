"""Block-tridiagonal solves against a dense torch.linalg.solve."""

import pytest
import torch

from rtg.linalg import block_tridiag_matmul, block_tridiag_solve

f64 = torch.float64


def dense(diag, lower, upper=None):
    """The dense matrix of a block-tridiagonal system (reference construction)."""
    *batch, n, b, _ = diag.shape
    upper = lower.transpose(-1, -2) if upper is None else upper
    a = torch.zeros(*batch, n * b, n * b, dtype=diag.dtype)
    for k in range(n):
        a[..., k * b:(k + 1) * b, k * b:(k + 1) * b] = diag[..., k, :, :]
        if k + 1 < n:
            a[..., (k + 1) * b:(k + 2) * b, k * b:(k + 1) * b] = lower[..., k, :, :]
            a[..., k * b:(k + 1) * b, (k + 1) * b:(k + 2) * b] = upper[..., k, :, :]
    return a


def random_spd(batch, n, b, gen):
    """A random SPD block-tridiagonal matrix: BᵀB-like diagonal dominance from random blocks."""
    lower = torch.randn(batch, max(n - 1, 0), b, b, generator=gen, dtype=f64)
    m = torch.randn(batch, n, b, b, generator=gen, dtype=f64)
    diag = m @ m.transpose(-1, -2) + 4 * b * torch.eye(b, dtype=f64)
    return diag, lower


def random_kkt(batch, n, nx, nc, gen):
    """Stage-ordered KKT blocks [[H, Cᵀ], [C, 0]] with stage couplings in both H and C (indefinite)."""
    b = nx + nc
    diag = torch.zeros(batch, n, b, b, dtype=f64)
    h = torch.randn(batch, n, nx, nx, generator=gen, dtype=f64)
    diag[..., :nx, :nx] = h @ h.transpose(-1, -2) + torch.eye(nx, dtype=f64)
    c = torch.randn(batch, n, nc, nx, generator=gen, dtype=f64)
    diag[..., nx:, :nx] = c
    diag[..., :nx, nx:] = c.transpose(-1, -2)
    lower = torch.zeros(batch, max(n - 1, 0), b, b, dtype=f64)
    lower[..., nx:, :nx] = torch.randn(batch, max(n - 1, 0), nc, nx, generator=gen, dtype=f64)  # C couples x_{k}
    lower[..., :nx, :nx] = 0.1 * torch.randn(batch, max(n - 1, 0), nx, nx, generator=gen, dtype=f64)
    return diag, lower


def relative_residual(diag, lower, x, rhs, upper=None):
    return float((block_tridiag_matmul(diag, lower, x, upper) - rhs).norm() / rhs.norm())


@pytest.mark.parametrize("method", ["thomas", "cyclic"])
@pytest.mark.parametrize("n, b", [(1, 3), (2, 5), (7, 4), (8, 20), (33, 6), (64, 20), (256, 3), (5, 64)])
def test_spd_systems_match_dense_solve(method, n, b):
    gen = torch.Generator().manual_seed(n * 100 + b)
    diag, lower = random_spd(3, n, b, gen)
    rhs = torch.randn(3, n, b, generator=gen, dtype=f64)
    x = block_tridiag_solve(diag, lower, rhs, method=method)
    ref = torch.linalg.solve(dense(diag, lower), rhs.reshape(3, n * b)).reshape(3, n, b)
    assert relative_residual(diag, lower, x, rhs) <= 1e-10
    assert torch.allclose(x, ref, rtol=1e-9, atol=1e-10)


@pytest.mark.parametrize("n", [1, 2, 9, 30, 64])
def test_indefinite_kkt_systems_with_and_without_regularisation(n):
    gen = torch.Generator().manual_seed(n)
    nx, nc = 6, 3
    diag, lower = random_kkt(4, n, nx, nc, gen)
    rhs = torch.randn(4, n, nx + nc, 2, generator=gen, dtype=f64)  # several right-hand sides
    a = dense(diag, lower)
    assert torch.linalg.eigvalsh(a).min() < 0  # truly indefinite
    ref = torch.linalg.solve(a, rhs.reshape(4, n * (nx + nc), 2)).reshape(rhs.shape)
    thomas = block_tridiag_solve(diag, lower, rhs, method="thomas")
    cyclic = block_tridiag_solve(diag, lower, rhs, method="cyclic")
    assert relative_residual(diag, lower, thomas, rhs) <= 1e-10
    assert relative_residual(diag, lower, cyclic, rhs) <= 1e-10
    assert torch.allclose(thomas, cyclic, rtol=1e-8, atol=1e-9) and torch.allclose(thomas, ref, rtol=1e-8, atol=1e-9)
    # quasi-definite shift (+δ primal, -δ dual) plus refinement recovers the unshifted solution
    shift = torch.cat([torch.full((nx,), 1e-6), torch.full((nc,), -1e-6)]).to(f64).expand(4, n, nx + nc)
    refined = block_tridiag_solve(diag, lower, rhs, method="cyclic", shift=shift, refine=2)
    assert relative_residual(diag, lower, refined, rhs) <= 1e-10


def test_singular_pivot_block_needs_the_quasi_definite_shift():
    """A KKT stage [[0, cᵀ], [c, 0]] with a zero Hessian block is a singular pivot for unpivoted
    block elimination, although the whole matrix is regular."""
    gen = torch.Generator().manual_seed(3)
    nx, nc, n = 2, 1, 6
    diag, lower = random_kkt(1, n, nx, nc, gen)
    diag[..., 0, :nx, :nx] = 0.0
    rhs = torch.randn(1, n, nx + nc, generator=gen, dtype=f64)
    a = dense(diag, lower)
    assert torch.linalg.matrix_rank(a) == a.shape[-1]
    assert torch.linalg.matrix_rank(diag[0, 0]) < nx + nc
    plain = block_tridiag_solve(diag, lower, rhs, method="thomas")
    assert not torch.isfinite(plain).all() or relative_residual(diag, lower, plain, rhs) > 1e-6
    shift = torch.cat([torch.full((nx,), 1e-8), torch.full((nc,), -1e-8)]).to(f64).expand(1, n, nx + nc)
    for method in ("thomas", "cyclic"):
        x = block_tridiag_solve(diag, lower, rhs, method=method, shift=shift, refine=3)
        assert relative_residual(diag, lower, x, rhs) <= 1e-10, method


@pytest.mark.parametrize("n", [1, 2, 17, 64])
def test_sparse_coupling_matches_dense_on_sqp_structured_kkt(n):
    """The SQP's quasi-definite KKT [[ρI, Aᵀ], [A, −ρI]] with A block lower-bidiagonal: stages couple
    only through ∂E_k/∂v_{k-1} (rows μ_k, columns v_{k-1}), which ``coupling`` exploits."""
    gen = torch.Generator().manual_seed(n)
    nv, batch, rho = 7, 3, 1e-3
    own = torch.randn(batch, n, nv, nv, generator=gen, dtype=f64)
    diag = torch.zeros(batch, n, 2 * nv, 2 * nv, dtype=f64)
    diag[..., :nv, :nv] = rho * torch.eye(nv, dtype=f64)
    diag[..., nv:, :nv], diag[..., :nv, nv:] = own, own.transpose(-1, -2)
    diag[..., nv:, nv:] = -rho * torch.eye(nv, dtype=f64)
    lower = torch.zeros(batch, n - 1, 2 * nv, 2 * nv, dtype=f64)
    lower[..., nv:, :nv] = torch.randn(batch, n - 1, nv, nv, generator=gen, dtype=f64)
    rhs = torch.randn(batch, n, 2 * nv, generator=gen, dtype=f64)
    ref = torch.linalg.solve(dense(diag, lower), rhs.flatten(-2)).unflatten(-1, (n, 2 * nv))
    x = block_tridiag_solve(diag, lower, rhs, method="thomas", coupling=(slice(nv, None), slice(0, nv)),
                            refine=1)
    assert relative_residual(diag, lower, x, rhs) <= 1e-10
    assert torch.allclose(x, ref, rtol=1e-8, atol=1e-8)


def test_unsymmetric_upper_and_float32():
    gen = torch.Generator().manual_seed(4)
    diag, lower = random_spd(2, 10, 4, gen)
    upper = torch.randn(2, 9, 4, 4, generator=gen, dtype=f64)
    rhs = torch.randn(2, 10, 4, generator=gen, dtype=f64)
    for method in ("thomas", "cyclic"):
        x = block_tridiag_solve(diag, lower, rhs, upper=upper, method=method)
        assert relative_residual(diag, lower, x, rhs, upper) <= 1e-10
        x32 = block_tridiag_solve(diag.float(), lower.float(), rhs.float(), upper=upper.float(), method=method)
        assert x32.dtype == torch.float32 and relative_residual(diag, lower, x32.double(), rhs, upper) <= 1e-5


def test_bad_shapes_and_arguments_are_named():
    diag = torch.eye(3).repeat(4, 1, 1)
    with pytest.raises(ValueError, match="lower must have shape"):
        block_tridiag_solve(diag, torch.zeros(4, 3, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="rhs must have shape"):
        block_tridiag_solve(diag, torch.zeros(3, 3, 3), torch.zeros(4, 2))
    with pytest.raises(ValueError, match="method must be one of"):
        block_tridiag_solve(diag, torch.zeros(3, 3, 3), torch.zeros(4, 3), method="lu")
    with pytest.raises(ValueError, match="diag must have shape"):
        block_tridiag_solve(torch.zeros(4, 3), torch.zeros(3, 3, 3), torch.zeros(4, 3))
    with pytest.raises(ValueError, match="refine must be"):
        block_tridiag_solve(diag, torch.zeros(3, 3, 3), torch.zeros(4, 3), refine=-1)
    with pytest.raises(ValueError, match="coupling must be"):
        block_tridiag_solve(diag, torch.zeros(3, 3, 3), torch.zeros(4, 3), coupling=(0, 3))
