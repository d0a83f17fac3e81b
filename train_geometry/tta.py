"""Test-time augmentation over the 8 symmetries of the square (the dihedral group D4).

Transform ``k`` (``0 <= k < 8``) acts on the last two axes ``(..., H, W)`` of a numpy array or a
torch tensor: first ``rot = k % 4`` quarter turns (``np.rot90`` / ``torch.rot90`` on the axes
``(-2, -1)``: counter-clockwise as displayed, row 0 at the top), then, when ``k >= 4``, a
left-right mirror (flip of the last axis). ``k = 0`` is the identity. The set is the same as the
authors' ``get_cannonical_transformations`` (identity, flips, rotations and their compositions),
listed in a different order.

For a model ``f`` that maps an image to a grid with the same orientation, the TTA prediction is
``reduce_k inverse_k(f(transform_k(x)))``. Because the reduction is element-wise and the 8
transforms form a group, the TTA prediction is exactly equivariant: ``tta(f)(T x) = T tta(f)(x)``
for every ``T`` of the group (the set of 8 inputs is the same, only permuted).
"""

from __future__ import annotations

import numpy as np

__all__ = ["N_TRANSFORMS", "REDUCTIONS", "dihedral", "dihedral_inverse", "reduce_stack",
           "tta_predict", "check_reduce"]

N_TRANSFORMS = 8
#: how the aligned predictions are combined (:func:`reduce_stack`), the default first
REDUCTIONS = ("median", "mean")


def _is_torch(x) -> bool:
    return type(x).__module__.startswith("torch")


def _check_k(k) -> int:
    k = int(k)
    if not 0 <= k < N_TRANSFORMS:
        raise ValueError(f"transform index must be in 0..7, got {k}")
    return k


def dihedral(x, k: int):
    """Apply transform ``k`` to the last two axes of ``x`` (numpy array or torch tensor).

    Parameters
    ----------
    x : (..., H, W) array or tensor
        Square in the last two axes when ``k % 4`` is odd and the output must stack with others.
    k : int
        0..7: ``k % 4`` quarter turns, then a left-right flip when ``k >= 4``.

    Returns
    -------
    (..., H, W) or (..., W, H), same type as ``x`` (numpy returns a view).
    """
    k = _check_k(k)
    rot, flip = k % 4, k >= 4
    if _is_torch(x):
        import torch

        y = torch.rot90(x, rot, dims=(-2, -1)) if rot else x
        return torch.flip(y, dims=(-1,)) if flip else y
    y = np.rot90(x, rot, axes=(-2, -1)) if rot else np.asarray(x)
    return y[..., ::-1] if flip else y


def dihedral_inverse(x, k: int):
    """Undo :func:`dihedral` ``k``: ``dihedral_inverse(dihedral(x, k), k) == x`` exactly."""
    k = _check_k(k)
    rot, flip = k % 4, k >= 4
    if _is_torch(x):
        import torch

        y = torch.flip(x, dims=(-1,)) if flip else x
        return torch.rot90(y, -rot, dims=(-2, -1)) if rot else y
    y = np.asarray(x)[..., ::-1] if flip else np.asarray(x)
    return np.rot90(y, -rot, axes=(-2, -1)) if rot else y


def check_reduce(reduce, what: str = "reduce", allow_none: bool = False) -> None:
    """``ValueError`` naming ``what`` unless ``reduce`` is one of :data:`REDUCTIONS` (or
    ``None`` with ``allow_none``)."""
    if reduce in REDUCTIONS or (allow_none and reduce is None):
        return
    names = [repr(r) for r in ((None,) if allow_none else ()) + REDUCTIONS]
    raise ValueError(f"{what} must be {', '.join(names[:-1])} or {names[-1]}, got {reduce!r}")


def reduce_stack(stack, reduce: str = "median", dim: int = 0):
    """Reduce a stack of aligned predictions along ``dim``.

    ``"median"`` is the numpy definition (mean of the two middle values for an even count: with
    8 predictions, the mean of the 4th and 5th), not ``torch.median``'s lower middle value.
    ``"mean"`` is the arithmetic mean.
    """
    check_reduce(reduce)
    if _is_torch(stack):
        if reduce == "mean":
            return stack.mean(dim=dim)
        n = stack.shape[dim]
        if n == 0:
            raise ValueError("reduce_stack: empty stack")
        s = stack.sort(dim=dim).values
        if n % 2:
            return s.select(dim, n // 2)
        return (s.select(dim, n // 2 - 1) + s.select(dim, n // 2)) / 2
    stack = np.asarray(stack)
    return np.median(stack, axis=dim) if reduce == "median" else stack.mean(axis=dim)


def tta_predict(model, x, reduce: str = "median", transforms=range(N_TRANSFORMS)):
    """Run ``model`` on the transformed inputs and reduce the back-transformed outputs.

    Parameters
    ----------
    model : callable
        Maps a ``(N, C, S, S)`` tensor to an ``(N, G, G)`` tensor (grid aligned with the image).
    x : (B, C, S, S) torch tensor
        Model-ready (normalised) images, square.
    reduce : {"median", "mean"}
    transforms : iterable of int
        Subset of 0..7 to use (all 8 by default; ``[0]`` disables TTA).

    Returns
    -------
    (B, G, G) tensor
        One forward pass over the ``B * len(transforms)`` images (batch the calls yourself when
        memory is short).
    """
    import torch

    ks = [_check_k(k) for k in transforms]
    if x.ndim != 4 or x.shape[-1] != x.shape[-2]:
        raise ValueError(f"tta_predict: expected a (B, C, S, S) batch, got {tuple(x.shape)}")
    b = x.shape[0]
    batch = torch.cat([dihedral(x, k) for k in ks], dim=0)
    out = model(batch)
    if out.ndim != 3 or out.shape[-1] != out.shape[-2]:
        raise ValueError(f"tta_predict: model must return (N, G, G), got {tuple(out.shape)}")
    aligned = torch.stack([dihedral_inverse(out[i * b:(i + 1) * b], k) for i, k in enumerate(ks)])
    if len(ks) == 1:
        return aligned[0]
    return reduce_stack(aligned, reduce, dim=0)
