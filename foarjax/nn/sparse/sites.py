"""Active voxel sites of a batch of sparse tensors: coordinate keys, sorted unique sets, downsampling.

A batch is stored per sample with a static capacity ``M``: ``coords (B, M, 3) int32``, ``keys (B, M)
uint32`` sorted ascending, ``valid (B, M) bool`` (True = an active site). Padding rows sit at the end
with the sentinel key and coordinates 0. The batch index is the leading axis.

Keys pack the three integer coordinates (in original voxel units, i.e. multiples of the tensor
stride) into 31 bits: x and y in [-512, 511], z in [-1024, 1023]. At 5 mm voxels that is +-2.56 m
sideways and +-5.12 m in depth (camera frame), wider than the +-2 m the positional encoding clamps
to. Ascending key order is lexicographic (x, y, z) order.

A level with more distinct sites than its capacity is thinned, not cut: every site is kept or dropped by
a fixed hash of its key, with the keep probability that fills the capacity with a 2-sigma margin, so the
kept sites cover the whole scene evenly (a cut would keep the smallest keys: one slab of it). A sample
that fits keeps every site. Same keys, same sites: the rule is deterministic.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

KEY_BITS = (10, 10, 11)
COORD_MIN = np.array([-(1 << (b - 1)) for b in KEY_BITS], np.int32)
COORD_MAX = np.array([(1 << (b - 1)) - 1 for b in KEY_BITS], np.int32)
SENTINEL_KEY = np.uint32(0xFFFFFFFF)
_SHIFTS = (KEY_BITS[1] + KEY_BITS[2], KEY_BITS[2], 0)


class SparseSites(NamedTuple):
    """Active sites of one tensor-stride level, padded to a static capacity ``M``."""

    coords: jax.Array  # (B, M, 3) int32, original voxel units, 0 on padding rows
    keys: jax.Array    # (B, M) uint32, ascending; SENTINEL_KEY on padding rows
    valid: jax.Array   # (B, M) bool

    @property
    def batch_index(self) -> jax.Array:
        """(B, M) int32 sample index of every row (ME's leading coordinate column)."""
        b, m = self.valid.shape
        return jnp.broadcast_to(jnp.arange(b, dtype=jnp.int32)[:, None], (b, m))


def in_key_range(coords: jax.Array) -> jax.Array:
    """(..., 3) int32 -> (...) bool: the coordinate is representable as a key."""
    return jnp.all((coords >= COORD_MIN) & (coords <= COORD_MAX), axis=-1)


def encode_keys(coords: jax.Array, valid: jax.Array) -> jax.Array:
    """(..., 3) int32 coordinates -> (...) uint32 keys; invalid or out-of-range -> SENTINEL_KEY."""
    offset = (coords - COORD_MIN).astype(jnp.uint32)
    key = (offset[..., 0] << _SHIFTS[0]) | (offset[..., 1] << _SHIFTS[1]) | offset[..., 2]
    return jnp.where(valid & in_key_range(coords), key, SENTINEL_KEY)


def decode_keys(keys: jax.Array) -> jax.Array:
    """(...) uint32 keys -> (..., 3) int32 coordinates (meaningless for SENTINEL_KEY)."""
    parts = [(keys >> shift) & ((1 << bits) - 1) for shift, bits in zip(_SHIFTS, KEY_BITS)]
    return jnp.stack(parts, axis=-1).astype(jnp.int32) + COORD_MIN


class UniqueSites(NamedTuple):
    """Result of ``unique_sites`` for one sample."""

    site_keys: jax.Array      # (capacity,) uint32, ascending, SENTINEL_KEY padding
    order: jax.Array          # (N,) int32, the permutation that sorts the input keys
    sorted_site: jax.Array    # (N,) int32, site of each sorted input; ``capacity`` = dropped or invalid
    num_unique: jax.Array     # () int32, distinct valid keys before truncation to capacity


def key_hash_unit(keys: jax.Array) -> jax.Array:
    """(...) uint32 keys -> (...) float32 in [0, 1): a fixed integer hash (murmur3's finalizer) of each key,
    uniform over keys, for thinning an overflowing level."""
    h = keys.astype(jnp.uint32)
    h = (h ^ (h >> 16)) * jnp.uint32(0x85EBCA6B)
    h = (h ^ (h >> 13)) * jnp.uint32(0xC2B2AE35)
    h = h ^ (h >> 16)
    return (h >> 8).astype(jnp.float32) * np.float32(1.0 / (1 << 24))


def keep_fraction(num_unique: jax.Array, capacity: int) -> jax.Array:
    """Share of the distinct sites an overflowing level keeps: (capacity - 2 sqrt(capacity)) / num_unique,
    so the kept count (binomial) stays within the capacity but for ~2 % of samples; 1 when they fit."""
    target = max(capacity - 2.0 * float(np.sqrt(capacity)), 1.0)
    return jnp.where(num_unique > capacity, target / jnp.maximum(num_unique, 1).astype(jnp.float32), 1.0)


def kept_by_hash(keys: jax.Array, num_sites: jax.Array, capacity: int) -> jax.Array:
    """(...) bool: the sites an overflowing set of ``num_sites`` (broadcast against ``keys``) keeps by
    ``key_hash_unit`` < ``keep_fraction``; all True when they fit. The caller still caps the count."""
    return key_hash_unit(keys) < keep_fraction(num_sites, capacity)


def unique_sites(keys: jax.Array, capacity: int) -> UniqueSites:
    """Distinct keys of one sample (sentinel = invalid), at most ``capacity`` of them kept.

    keys: (N,) uint32. When more than ``capacity`` are distinct, each is kept with ``keep_fraction``
    according to ``key_hash_unit`` (a spatially even thinning, see the module docstring); if the kept ones
    still exceed the capacity (rare), the largest of them are dropped. Nothing is wrapped into other sites.
    """
    order = jnp.argsort(keys, stable=True).astype(jnp.int32)
    sorted_keys = keys[order]
    is_valid = sorted_keys != SENTINEL_KEY
    first = jnp.concatenate([jnp.ones((1,), bool), sorted_keys[1:] != sorted_keys[:-1]])
    is_new = is_valid & first
    num_unique = jnp.sum(is_new, dtype=jnp.int32)
    chosen = is_valid & kept_by_hash(sorted_keys, num_unique, capacity)  # duplicates share their key's hash
    chosen_new = is_new & chosen
    rank = jnp.cumsum(chosen_new.astype(jnp.int32)) - 1  # duplicates share their first entry's rank
    kept = chosen & (rank < capacity)
    sorted_site = jnp.where(kept, rank, capacity).astype(jnp.int32)
    write_at = jnp.where(chosen_new & (rank < capacity), rank, capacity)
    site_keys = jnp.full((capacity,), SENTINEL_KEY, jnp.uint32).at[write_at].set(sorted_keys, mode="drop")
    return UniqueSites(site_keys, order, sorted_site, num_unique)


def sites_from_keys(site_keys: jax.Array) -> SparseSites:
    """(B, M) uint32 sorted keys -> SparseSites with decoded coordinates (0 on padding)."""
    valid = site_keys != SENTINEL_KEY
    coords = jnp.where(valid[..., None], decode_keys(site_keys), 0)
    return SparseSites(coords, site_keys, valid)


def downsample_sites(sites: SparseSites, stride_out: int, capacity: int) -> tuple[SparseSites, jax.Array]:
    """Output sites of a strided op: floor(c / stride_out) * stride_out of the active input sites.

    ME semantics (non-generative, true floor, also for negative coordinates). Returns the new sites
    (capacity rows, lexicographically sorted) and (B,) int32 number of distinct output sites before
    truncation to ``capacity``.
    """
    floored = jnp.floor_divide(sites.coords, stride_out) * stride_out
    keys = encode_keys(floored, sites.valid)
    unique = jax.vmap(lambda k: unique_sites(k, capacity))(keys)
    return sites_from_keys(unique.site_keys), unique.num_unique
