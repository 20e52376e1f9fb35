"""A pytree of arrays held as one flat float32 buffer: the layout the trainer keeps its parameters, AdamW
moments and EMA in (``TrainConfig.flat_update``), so that clipping, AdamW and EMA are a handful of
kernels over one buffer instead of ~10 per parameter array.

    flat = FlatTree.of(params)       # one (n,) float32 buffer; the tree's structure rides along, static
    params = flat.tree()             # the arrays again, shapes and dtypes as they were (exact)

``FlatTree`` is itself a pytree with a single leaf, ``buffer``, and the structure as static aux data: two
FlatTrees of the same tree have the same pytree structure, so ``tree_map`` over params, gradients and
moments (``foarjax.training.optim``) maps over the one buffer. Gradients of a loss that reads
``flat.tree()`` come back as a FlatTree. Pure, jittable, MuJoCo-free.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np


@jax.tree_util.register_pytree_node_class
class FlatTree:
    """``buffer``: (n,) float32, the leaves of a tree concatenated in ``tree_leaves`` order; ``layout``:
    (treedef, shapes, dtype names), static."""

    def __init__(self, buffer, layout):
        self.buffer, self.layout = buffer, layout

    @classmethod
    def of(cls, tree: Any) -> "FlatTree":
        leaves, treedef = jax.tree_util.tree_flatten(tree)
        layout = (treedef, tuple(tuple(np.shape(x)) for x in leaves), tuple(jnp.dtype(x.dtype).name for x in leaves))
        buffer = (jnp.concatenate([jnp.ravel(x).astype(jnp.float32) for x in leaves]) if leaves
                  else jnp.zeros((0,), jnp.float32))
        return cls(buffer, layout)

    def tree(self, dtype=None) -> Any:
        """The arrays cut back out of the buffer, in their own dtypes (or ``dtype``)."""
        treedef, shapes, dtypes = self.layout
        out, start = [], 0
        for shape, name in zip(shapes, dtypes):
            size = math.prod(shape)
            out.append(self.buffer[start:start + size].reshape(shape).astype(dtype or name))
            start += size
        return jax.tree_util.tree_unflatten(treedef, out)

    def tree_flatten(self):
        return (self.buffer,), self.layout

    @classmethod
    def tree_unflatten(cls, layout, children):
        return cls(children[0], layout)

    def __repr__(self) -> str:
        return f"FlatTree({len(self.layout[1])} arrays, buffer {getattr(self.buffer, 'shape', '?')})"


def as_tree(tree_or_flat: Any, dtype=None) -> Any:
    """A FlatTree's arrays, or anything else unchanged."""
    return tree_or_flat.tree(dtype) if isinstance(tree_or_flat, FlatTree) else tree_or_flat
