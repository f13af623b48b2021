"""Orthonormal DCT-II as a matrix product (differentiable, any device), e.g. along the K neighbours (FGF-Net)."""

from __future__ import annotations

import functools
import math

import torch

from lpr_core.nn.sampling import check_positive_int


def dct_matrix(n: int, device: torch.device | str | None = None, dtype: torch.dtype | None = None) -> torch.Tensor:
    """The (n, n) orthonormal DCT-II matrix D (D @ x transforms x; D.T inverts it), cached per size, device, dtype.
    The cached tensor is shared: do not modify it in place."""
    check_positive_int(n, "n")
    return _cached_dct_matrix(int(n), torch.device(device) if device is not None else torch.device("cpu"),
                              dtype or torch.get_default_dtype())


@functools.lru_cache(maxsize=64)
def _cached_dct_matrix(n: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    with torch.inference_mode(False):  # a matrix first made under inference mode must still serve autograd later
        return _make_dct_matrix(n, device, dtype)


def _make_dct_matrix(n: int, device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    k = torch.arange(n, dtype=torch.float64)[:, None]
    i = torch.arange(n, dtype=torch.float64)[None, :]
    basis = torch.cos(math.pi * k * (2 * i + 1) / (2 * n)) * math.sqrt(2.0 / n)
    basis[0] /= math.sqrt(2.0)
    return basis.to(device=device, dtype=dtype)


def dct_ii(x: torch.Tensor, dim: int = -1) -> torch.Tensor:
    """Orthonormal DCT-II of x along dim (equals scipy.fft.dct(x, type=2, norm="ortho", axis=dim))."""
    moved = x.movedim(dim, -1)
    out = moved @ dct_matrix(moved.shape[-1], moved.device, moved.dtype).T
    return out.movedim(-1, dim)
