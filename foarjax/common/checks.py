"""Input validation at API boundaries (host side, before jit): errors that name the problem."""

from __future__ import annotations

from typing import Sequence

import numpy as np


def check_array(name: str, x, shape: Sequence[int | None] | None = None, *, finite: bool = True,
                dtype_kind: str | None = None) -> None:
    """Raise ValueError if ``x`` has the wrong rank/shape (None = any size), dtype kind or non-finite values.

    ``dtype_kind`` is a numpy kind string such as "f" (float), "iu" (integer) or "b" (bool).
    Tracers (inside jit) are only shape-checked.
    """
    got = tuple(np.shape(x))
    if shape is not None:
        want = tuple(shape)
        if len(got) != len(want) or any(w is not None and w != g for w, g in zip(want, got)):
            pretty = "(" + ", ".join("*" if w is None else str(w) for w in want) + ")"
            raise ValueError(f"{name}: expected shape {pretty}, got {got}")
    dtype = getattr(x, "dtype", None)
    if dtype_kind is not None and dtype is not None and _kind(dtype) not in dtype_kind:
        raise ValueError(f"{name}: expected dtype kind {dtype_kind!r}, got {dtype}")
    if finite and _is_concrete(x) and dtype is not None and _kind(dtype) == "f":
        values = np.asarray(x, dtype=np.float32)
        if not np.all(np.isfinite(values)):
            bad = int(np.size(values) - np.count_nonzero(np.isfinite(values)))
            raise ValueError(f"{name}: contains {bad} NaN/Inf value(s)")


def _kind(dtype) -> str:
    """numpy's dtype kind, with bfloat16 and the other ml_dtypes floats counted as "f"."""
    import jax.numpy as jnp

    return "f" if jnp.issubdtype(dtype, jnp.floating) else np.dtype(dtype).kind


def _is_concrete(x) -> bool:
    try:
        import jax

        return not isinstance(x, jax.core.Tracer)
    except ImportError:
        return True
