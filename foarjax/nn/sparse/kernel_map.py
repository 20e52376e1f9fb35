"""Kernel maps by hash lookup: for every output site, the row of each kernel offset's input site.

Computed on device from coordinates alone (sorted keys + ``searchsorted``), inside jit. A map is
``(B, M_out, K) int32``; a missing neighbour points at row ``M_in``, which the convolutions read as a
zero row, so no scatter is needed in the forward pass.

Offsets follow MinkowskiEngine, in units of the *input* tensor stride ``s_in``: odd kernels span
``{-k//2, ..., k//2}`` centred on the output coordinate, even kernels ``{0, ..., k-1}`` anchored at it.
Offset ``(dx, dy, dz)`` has index ``((dx - lo) * k + (dy - lo)) * k + (dz - lo)``, so a (K, C_in, C_out)
weight reshapes to a (k, k, k, C_in, C_out) DHWIO kernel with spatial axes (x, y, z).
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.nn.sparse.sites import SENTINEL_KEY, SparseSites, encode_keys

# jnp.searchsorted's method. "scan" is one while loop of log2(M_in) iterations: fastest on a CPU, but
# on a GPU every iteration is a kernel launch, a device copy and a host-side loop test (3.7 of the 26 ms
# FoAR ``small`` train step on one NVIDIA H100 went to it). "scan_unrolled" issues the same ~13
# iterations as straight-line kernels. None: choose by backend (``search_method``).
SEARCH_METHOD: str | None = None


def search_method() -> str:
    """The searchsorted method used for kernel maps: ``SEARCH_METHOD`` or, if None, by default backend."""
    if SEARCH_METHOD is not None:
        return SEARCH_METHOD
    return "scan" if jax.default_backend() == "cpu" else "scan_unrolled"


def kernel_offsets(kernel_size: int) -> np.ndarray:
    """(k**3, 3) int32 offsets in units of the input stride, in weight-row order."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    lo = -(kernel_size // 2) if kernel_size % 2 else 0
    axis = range(lo, lo + kernel_size)
    return np.array(list(itertools.product(axis, axis, axis)), np.int32)


def lookup_rows(input_sites: SparseSites, query_coords: jax.Array, query_valid: jax.Array) -> jax.Array:
    """Row of each query coordinate among the input sites, or ``M_in`` where it is not active.

    query_coords: (B, Q..., 3) int32, query_valid: (B, Q...) bool -> (B, Q...) int32.
    """
    num_in = input_sites.keys.shape[1]
    query_keys = encode_keys(query_coords, query_valid)
    flat = query_keys.reshape(query_keys.shape[0], -1)
    method = search_method()
    rows = jax.vmap(lambda keys, q: jnp.searchsorted(keys, q, method=method))(input_sites.keys, flat)
    rows = jnp.minimum(rows, num_in - 1).astype(jnp.int32)
    found = jnp.take_along_axis(input_sites.keys, rows, axis=1) == flat
    # Invalid queries and padding rows both carry the sentinel key: they must not match each other.
    found = found & (flat != SENTINEL_KEY)
    return jnp.where(found, rows, num_in).reshape(query_keys.shape)


def neighbour_map(input_sites: SparseSites, output_sites: SparseSites, kernel_size: int,
                  input_stride: int) -> jax.Array:
    """(B, M_out, k**3) int32 rows of the input sites at ``u + offset * input_stride``."""
    offsets = jnp.asarray(kernel_offsets(kernel_size) * input_stride)
    query = output_sites.coords[:, :, None, :] + offsets
    query_valid = jnp.broadcast_to(output_sites.valid[:, :, None], query.shape[:-1])
    return lookup_rows(input_sites, query, query_valid)


def exact_site_map(input_sites: SparseSites, output_sites: SparseSites) -> jax.Array:
    """(B, M_out, 1) int32 row of the input site exactly at each output coordinate (1x1 strided conv)."""
    return neighbour_map(input_sites, output_sites, kernel_size=1, input_stride=1)
