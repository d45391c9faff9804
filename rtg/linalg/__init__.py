"""Batched structured linear algebra for the reverse simulator's KKT systems."""

from rtg.linalg.block_tridiag import SOLVE_METHODS, block_tridiag_matmul, block_tridiag_solve

__all__ = ["SOLVE_METHODS", "block_tridiag_matmul", "block_tridiag_solve"]
