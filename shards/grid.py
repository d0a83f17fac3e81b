"""Area averaging onto the thickness grid (the 19 x 19 mask and any other grid).

The one implementation used by the generator (the stored ``thick{grid}.npy``), the schema
check and the training loader (its targets, after augmentation).
"""

from __future__ import annotations

from typing import Tuple, Union

import numpy as np

__all__ = ["area_weights", "area_average"]


def area_weights(n: int, g: int) -> np.ndarray:
    """(g, n) float64 matrix averaging n unit cells onto g equal cells by overlap length."""
    edges = np.arange(g + 1) * (n / g)
    lo = np.maximum(edges[:-1, None], np.arange(n)[None, :])
    hi = np.minimum(edges[1:, None], np.arange(n)[None, :] + 1.0)
    return np.clip(hi - lo, 0.0, None) * (g / n)


def area_average(a, grid: Union[int, Tuple[int, int]]) -> np.ndarray:
    """Exact area average of an (H, W) array onto a (grid, grid) (or (gh, gw)) grid.

    Each output cell is the mean of the input over the cell's rectangle, with partly
    covered input pixels weighted by their overlap, so H and W need not be multiples of
    the grid. Computed in float64 without BLAS (a block mean when H and W are multiples of
    the grid, plain einsum loops otherwise), so the result has the same bits on every
    machine, process and thread count: shard targets depend on it.

    Parameters
    ----------
    a : (H, W) array_like
    grid : int or (int, int)

    Returns
    -------
    (gh, gw) float32 (float64 for float64 input)

    Raises
    ------
    ValueError
        ``a`` is not a non-empty 2-D array, or the grid is not positive integers.
    """
    a = np.asarray(a)
    if a.ndim != 2 or a.size == 0:
        raise ValueError(f"area_average expects a non-empty (H, W) array, got {a.shape}")
    gh, gw = (grid, grid) if np.isscalar(grid) else tuple(grid)
    if int(gh) != gh or int(gw) != gw or gh < 1 or gw < 1:
        raise ValueError(f"grid must be positive integers, got {grid}")
    gh, gw = int(gh), int(gw)
    h, w = a.shape
    a64 = a.astype(np.float64)
    if h % gh == 0 and w % gw == 0:
        out = a64.reshape(gh, h // gh, gw, w // gw).mean(axis=(1, 3))
    else:
        out = np.einsum("ih,hw,jw->ij", area_weights(h, gh), a64, area_weights(w, gw),
                        optimize=False)
    return out if a.dtype == np.float64 else out.astype(np.float32)
