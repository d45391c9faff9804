"""Batched structured linear algebra for the reverse simulator's KKT systems."""

from rtg.linalg.block_tridiag import METHODS, block_tridiag_matmul, block_tridiag_solve

__all__ = ["METHODS", "block_tridiag_matmul", "block_tridiag_solve"]
