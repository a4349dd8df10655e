"""NumPy-style broadcasting of batch axes by nested ``vmap`` (nothing is materialised).

The kernels are written for one model and one sequence (or one training set). Parameters with
batch shape ``P`` and data with batch shape ``S`` are combined into batch shape
``broadcast(P, S)``: every batch level where at least one argument has size > 1 becomes one
``vmap``; arguments with size 1 there are passed with ``in_axes=None``. So 12 models against
10,000 windows of shape ``[W, 1, T, D]`` run as ``vmap_W(vmap_12(kernel))`` with each
model's parameters shared by the W windows rather than copied W times.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import jax
import numpy as np


def _batch_shape(tree, ranks) -> tuple[int, ...]:
    leaves = jax.tree.leaves(tree)
    rank_leaves = jax.tree.leaves(ranks)
    shapes = {tuple(x.shape[: x.ndim - r]) for x, r in zip(leaves, rank_leaves)}
    if len(shapes) != 1:
        raise ValueError(f"inconsistent batch shapes inside one argument: {sorted(shapes)}")
    return shapes.pop()


def broadcast_shape(*shapes: Sequence[int]) -> tuple[int, ...]:
    try:
        return tuple(np.broadcast_shapes(*[tuple(s) for s in shapes]))
    except ValueError:
        raise ValueError(
            "batch axes do not broadcast: " + " vs ".join(str(tuple(s)) for s in shapes)
        ) from None


def broadcast_apply(fn: Callable, args: Sequence[Any], ranks: Sequence[Any]):
    """Apply ``fn(*args)`` (written for unbatched args) over broadcast batch axes.

    Args:
        fn: function of unbatched arguments returning a pytree of arrays.
        args: pytrees whose leaves carry leading batch axes (``None`` entries pass through).
        ranks: for each arg, a pytree (or int for array args) of event ranks of its leaves.

    Returns:
        ``fn``'s outputs with leading axes ``broadcast(batch shapes)``.
    """
    idx = [i for i, a in enumerate(args) if a is not None]
    shapes = [_batch_shape(args[i], ranks[i]) for i in idx]
    full = broadcast_shape(*shapes)
    nb = len(full)
    mapped_levels = [lvl for lvl in range(nb) if full[lvl] != 1]  # size 0 maps too (empty result)
    new_args = list(args)
    in_axes_per_level = []
    for k, i in enumerate(idx):
        shp = (1,) * (nb - len(shapes[k])) + tuple(shapes[k])
        keep = [lvl for lvl in range(nb) if shp[lvl] != 1]
        new_args[i] = jax.tree.map(
            lambda x, r, shp=shp, keep=keep: x.reshape(tuple(shp[l] for l in keep) + x.shape[x.ndim - r:]),
            args[i], ranks[i],
        )
    for lvl in mapped_levels:
        axes = []
        for k, _i in enumerate(idx):
            shp = (1,) * (nb - len(shapes[k])) + tuple(shapes[k])
            axes.append(0 if shp[lvl] != 1 else None)
        in_axes_per_level.append(axes)

    def wrap(f, axes):
        in_axes = [None] * len(args)
        for k, i in enumerate(idx):
            in_axes[i] = axes[k]
        return jax.vmap(f, in_axes=tuple(in_axes))

    f = fn
    for axes in reversed(in_axes_per_level):
        f = wrap(f, axes)
    out = f(*new_args)
    n_mapped = len(mapped_levels)
    return jax.tree.map(lambda y: y.reshape(full + y.shape[n_mapped:]), out)
