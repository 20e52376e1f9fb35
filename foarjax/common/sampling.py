"""Random draws shared by the tasks' domain randomization and the experts' human-like variation."""

from __future__ import annotations

import jax


def uniform(key: jax.Array, bounds: tuple[float, float], shape: tuple[int, ...] = ()) -> jax.Array:
    """Float32 draws of ``shape``, uniform in [bounds[0], bounds[1])."""
    return jax.random.uniform(key, shape, minval=bounds[0], maxval=bounds[1])
