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

# How the kernel maps search the sorted keys: ``SparseEncoderConfig.kernel_map_search`` (None: by backend,
# see ``search_method``).
# - "scan" (jnp.searchsorted under vmap): one while loop of log2(M_in) probes. Fastest on a CPU (FoAR
#   ``small`` encoder fwd+bwd, batch 64, 12 288 points, 2-core CPU: 4.8 s, against 5.8 s for
#   "bisect_flat" and 8.8 s for "scan_unrolled"). On a GPU every iteration is its own kernel launch
#   (3.7 of the 26 ms FoAR ``small`` train step on one NVIDIA H100 went to it).
# - "scan_unrolled", "sort", "compare_all": the other jnp.searchsorted methods, for benchmarks. Vmapped,
#   each probe is a batched gather whose index array (an iota of the batch index beside each position)
#   XLA constant-folds into a constant of B x queries x 2 words (113 MB for one FoAR ``small`` level
#   at batch 64), which slows compilation (seen on the CPU and on one NVIDIA H100).
# - "bisect_flat" (``count_below``): our binary search, unrolled, over the batch's keys flattened to one
#   array, so every probe is a plain 1-D gather and nothing is constant-folded. The GPU default: the
#   FoAR ``small`` train step at batch 64 on one NVIDIA H100 took 24.1 ms with it against 26.8 ms with
#   "scan", but compiled in 88.6 s against 44.8 s (docs/performance.md). Short runs may prefer "scan".
SEARCH_METHODS = ("bisect_flat", "scan", "scan_unrolled", "sort", "compare_all")


def search_method(method: str | None = None) -> str:
    """The kernel maps' search method: ``method`` (a config's ``kernel_map_search``), else by backend ("scan"
    on CPU, "bisect_flat" elsewhere). Nothing but the config and the backend decides it: the method is part
    of the config a jitted function is keyed on (the trainer fills the field from
    ``$FOARJAX_KERNEL_MAP_SEARCH`` when it builds a run's config, ``foarjax.training.configs``)."""
    if method is None:
        return "scan" if jax.default_backend() == "cpu" else "bisect_flat"
    if method not in SEARCH_METHODS:
        raise ValueError(f"unknown kernel-map search method {method!r} (from the config's kernel_map_search); "
                         f"expected one of {SEARCH_METHODS}")
    return method


def _take_per_row(keys: jax.Array, rows: jax.Array) -> jax.Array:
    """(B, N) keys, (B, Q) int32 rows in [0, N) -> (B, Q) ``keys[b, rows[b, q]]`` as one 1-D gather."""
    num_rows, n = keys.shape
    row_start = jnp.arange(num_rows, dtype=jnp.int32)[:, None] * n
    return keys.reshape(-1).at[row_start + rows].get(mode="promise_in_bounds")


def count_below(keys: jax.Array, queries: jax.Array) -> jax.Array:
    """(B, N) keys ascending along each row, (B, Q) queries -> (B, Q) int32 number of the row's keys < query.

    That is ``searchsorted(keys[b], queries[b], side="left")`` for every row b, computed as a binary search
    by powers of two (log2 N + 1 probes, unrolled) over the rows flattened to one array.
    """
    n = keys.shape[1]
    count = jnp.zeros(queries.shape, jnp.int32)
    step = 1 << (n.bit_length() - 1) if n else 0  # the largest power of two <= n
    while step:  # static: one probe per bit of n
        candidate = count + step
        in_row = candidate <= n
        probe = _take_per_row(keys, jnp.where(in_row, candidate - 1, 0))
        count = jnp.where(in_row & (probe < queries), candidate, count)
        step >>= 1
    return count


def _first_not_below(keys: jax.Array, queries: jax.Array, method: str | None) -> jax.Array:
    """(B, N), (B, Q) -> (B, Q) int32 leftmost insertion row of each query, by ``search_method(method)``."""
    method = search_method(method)
    if method == "bisect_flat":
        return count_below(keys, queries)
    return jax.vmap(lambda k, q: jnp.searchsorted(k, q, method=method))(keys, queries).astype(jnp.int32)


def kernel_offsets(kernel_size: int) -> np.ndarray:
    """(k**3, 3) int32 offsets in units of the input stride, in weight-row order."""
    if kernel_size < 1:
        raise ValueError(f"kernel_size must be >= 1, got {kernel_size}")
    lo = -(kernel_size // 2) if kernel_size % 2 else 0
    axis = range(lo, lo + kernel_size)
    return np.array(list(itertools.product(axis, axis, axis)), np.int32)


def lookup_rows(input_sites: SparseSites, query_coords: jax.Array, query_valid: jax.Array, *,
                method: str | None = None) -> jax.Array:
    """Row of each query coordinate among the input sites, or ``M_in`` where it is not active.

    query_coords: (B, Q..., 3) int32, query_valid: (B, Q...) bool -> (B, Q...) int32. ``method``: the key
    search (``SEARCH_METHODS``; None: ``search_method``'s default); every method gives the same rows.
    """
    num_in = input_sites.keys.shape[1]
    query_keys = encode_keys(query_coords, query_valid)
    flat = query_keys.reshape(query_keys.shape[0], -1)
    rows = jnp.minimum(_first_not_below(input_sites.keys, flat, method), num_in - 1)
    found = _take_per_row(input_sites.keys, rows) == flat
    # Invalid queries and padding rows both carry the sentinel key: they must not match each other.
    found = found & (flat != SENTINEL_KEY)
    return jnp.where(found, rows, num_in).reshape(query_keys.shape)


def neighbour_map(input_sites: SparseSites, output_sites: SparseSites, kernel_size: int,
                  input_stride: int, *, method: str | None = None) -> jax.Array:
    """(B, M_out, k**3) int32 rows of the input sites at ``u + offset * input_stride``."""
    offsets = jnp.asarray(kernel_offsets(kernel_size) * input_stride)
    query = output_sites.coords[:, :, None, :] + offsets
    query_valid = jnp.broadcast_to(output_sites.valid[:, :, None], query.shape[:-1])
    return lookup_rows(input_sites, query, query_valid, method=method)


def exact_site_map(input_sites: SparseSites, output_sites: SparseSites, *, method: str | None = None) -> jax.Array:
    """(B, M_out, 1) int32 row of the input site exactly at each output coordinate (1x1 strided conv)."""
    return neighbour_map(input_sites, output_sites, kernel_size=1, input_stride=1, method=method)
