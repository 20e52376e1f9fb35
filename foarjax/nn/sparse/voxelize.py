"""Voxelization of a batch of padded point clouds into a padded sparse tensor (jittable, static capacity).

Duplicates (several points in one voxel) are merged by averaging their features with
``jax.ops.segment_sum``. The authors' code (MinkowskiEngine's default RANDOM_SUBSAMPLE) keeps one
hash-dependent point instead; the average is deterministic and uses every point.
"""

from __future__ import annotations

from typing import Literal, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.checks import check_array
from foarjax.nn.sparse.sites import (SENTINEL_KEY, SparseSites, encode_keys, in_key_range, sites_from_keys,
                                     unique_sites)


class VoxelizeStats(NamedTuple):
    """Per-sample bookkeeping of what did not fit; all (B,) int32."""

    num_voxels: jax.Array          # distinct occupied voxels before truncation to capacity
    num_dropped_voxels: jax.Array  # voxels a full level thinned out (sites.unique_sites)
    num_dropped_points: jax.Array  # valid in-range points that fell into dropped voxels
    num_out_of_range: jax.Array    # valid points whose voxel coordinate is outside the key range


def voxel_coordinates(xyz: jax.Array, voxel_size: float,
                      coord_rounding: Literal["floor", "trunc"] = "floor") -> jax.Array:
    """(..., 3) metres -> (..., 3) int32 voxel coordinates.

    "floor" gives equal-width voxels; "trunc" rounds toward zero like the authors' ``astype(int32)``
    (voxel 0 is then twice as wide along every axis). Non-finite inputs map to an out-of-range value.
    """
    scaled = xyz / voxel_size
    if coord_rounding == "floor":
        rounded = jnp.floor(scaled)
    elif coord_rounding == "trunc":
        rounded = jnp.trunc(scaled)
    else:
        raise ValueError(f"coord_rounding must be 'floor' or 'trunc', got {coord_rounding!r}")
    out_of_range = 1 << 20
    rounded = jnp.where(jnp.isfinite(rounded), jnp.clip(rounded, -out_of_range, out_of_range), out_of_range)
    return rounded.astype(jnp.int32)


def _check_valid_points_finite(xyz, feats, mask) -> None:
    """Padding rows may hold anything (e.g. NaN for missing depth); valid points must be finite."""
    if any(isinstance(a, jax.core.Tracer) for a in (xyz, feats, mask)):
        return
    valid = np.asarray(mask)
    for name, values in (("xyz", xyz), ("feats", feats)):
        bad = int(np.sum(~np.isfinite(np.asarray(values)[valid])))
        if bad:
            raise ValueError(f"{name}: {bad} NaN/Inf value(s) at valid (mask=True) points")


def voxelize(xyz: jax.Array, feats: jax.Array, mask: jax.Array, *, capacity: int, voxel_size: float = 0.005,
             coord_rounding: Literal["floor", "trunc"] = "floor") -> tuple[SparseSites, jax.Array, VoxelizeStats]:
    """Padded clouds -> occupied voxels with averaged features.

    xyz: (B, N, 3) float, metres (camera frame); feats: (B, N, C) float; mask: (B, N) bool, True = point.
    capacity: static number of voxel rows per sample (clipped to N). Returns ``(sites, voxel_feats
    (B, M, C) float32 with 0 on padding rows, stats)``; sites are sorted lexicographically by (x, y, z).
    """
    check_array("xyz", xyz, (None, None, 3), finite=False, dtype_kind="f")
    batch, num_points = xyz.shape[:2]
    check_array("feats", feats, (batch, num_points, None), finite=False, dtype_kind="f")
    check_array("mask", mask, (batch, num_points), dtype_kind="b")
    _check_valid_points_finite(xyz, feats, mask)
    if capacity < 1:
        raise ValueError(f"capacity must be >= 1, got {capacity}")
    if voxel_size <= 0:
        raise ValueError(f"voxel_size must be > 0, got {voxel_size}")
    capacity = min(capacity, max(num_points, 1))

    coords = voxel_coordinates(xyz, voxel_size, coord_rounding)
    representable = in_key_range(coords)
    keys = encode_keys(coords, mask)

    def one_sample(sample_keys, sample_feats):
        unique = unique_sites(sample_keys, capacity)
        sorted_feats = sample_feats[unique.order].astype(jnp.float32)
        sums = jax.ops.segment_sum(sorted_feats, unique.sorted_site, capacity, indices_are_sorted=True)
        counts = jax.ops.segment_sum(jnp.ones_like(unique.sorted_site), unique.sorted_site, capacity,
                                     indices_are_sorted=True)
        means = sums / jnp.maximum(counts, 1)[:, None].astype(jnp.float32)
        dropped_points = jnp.sum((sample_keys[unique.order] != SENTINEL_KEY)
                                 & (unique.sorted_site == capacity), dtype=jnp.int32)
        return unique.site_keys, means, unique.num_unique, dropped_points

    with jax.named_scope("voxelize"):  # names the step in device profiles
        site_keys, voxel_feats, num_voxels, dropped_points = jax.vmap(one_sample)(keys, feats)
    stats = VoxelizeStats(
        num_voxels=num_voxels,
        num_dropped_voxels=num_voxels - jnp.sum(site_keys != SENTINEL_KEY, axis=1, dtype=jnp.int32),
        num_dropped_points=dropped_points,
        num_out_of_range=jnp.sum(mask & ~representable, axis=1, dtype=jnp.int32),
    )
    return sites_from_keys(site_keys), voxel_feats, stats
