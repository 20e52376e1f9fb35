"""Sparse ResNet14 point-cloud encoder (MinkowskiEngine semantics), clouds -> padded voxel tokens.

    conv k3 (no bias) -> BN (momentum 0.02) -> ReLU -> sum-pool k2 s2            stride 1 -> 2
    4 x BasicBlock(planes[i], stride 2):                                         stride 2 -> 32
        conv3 s2 -> BN -> ReLU -> conv3 -> BN, + (1x1 s2 exact-site conv -> BN) -> ReLU
    1x1 conv with bias -> out_channels

Every level has a static site capacity (``capacity[0]`` voxels at stride 1, ..., ``capacity[-1]`` at
the last stride). A level that overflows is thinned evenly by a hash of the site keys
(``sites.unique_sites``), and so are the last level's sites when there are more than ``max_tokens``
(the authors keep an arbitrary, hash-ordered subset there too). Tokens stay in lexicographic (x, y, z)
order. Both rules are deterministic and counted by ``sparse_site_counts``.
BatchNorm statistics use the valid sites of the whole batch only.
"""

from __future__ import annotations

import dataclasses
from typing import Literal, NamedTuple, Optional

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.checks import check_array
from foarjax.common.config import lookup_preset
from foarjax.nn.norm import batch_norm, init_batch_norm
from foarjax.nn.sparse.conv import init_sparse_conv, linear_sites, sparse_conv, sum_pool
from foarjax.nn.sparse.kernel_map import SEARCH_METHODS, exact_site_map, neighbour_map
from foarjax.nn.sparse.sites import SparseSites, downsample_sites, kept_by_hash
from foarjax.nn.sparse.voxelize import voxelize


@dataclasses.dataclass(frozen=True)
class SparseEncoderConfig:
    """Static sizes of the sparse encoder. ``capacity`` has one entry per stride level (len(planes) + 2).
    ``kernel_map_search``: how the kernel maps search the sorted site keys (``kernel_map.SEARCH_METHODS``;
    every method gives the same maps, they differ in speed and compile time; None: the backend's choice,
    see ``kernel_map.search_method``)."""

    in_channels: int = 6
    out_channels: int = 512
    planes: tuple[int, ...] = (64, 128, 256, 512)
    voxel_size: float = 0.005
    capacity: tuple[int, ...] = (32768, 12288, 4096, 1024, 256, 128)
    max_tokens: int = 100
    coord_rounding: Literal["floor", "trunc"] = "floor"
    bn1_momentum: float = 0.02
    bn_momentum: float = 0.1
    kernel_map_search: Optional[Literal["bisect_flat", "scan", "scan_unrolled", "sort", "compare_all"]] = None

    def __post_init__(self):
        if len(self.capacity) != len(self.planes) + 2:
            raise ValueError(f"capacity needs {len(self.planes) + 2} entries (strides "
                             f"{self.strides}), got {len(self.capacity)}")
        if min(self.capacity) < 1 or self.max_tokens < 1 or min(self.planes) < 1:
            raise ValueError("capacity, max_tokens and planes must be positive")
        if self.coord_rounding not in ("floor", "trunc"):
            raise ValueError(f"coord_rounding must be 'floor' or 'trunc', got {self.coord_rounding!r}")
        if self.kernel_map_search is not None and self.kernel_map_search not in SEARCH_METHODS:
            raise ValueError(f"unknown kernel-map search method {self.kernel_map_search!r}; expected one of "
                             f"{SEARCH_METHODS} or None (the backend's choice)")

    @property
    def strides(self) -> tuple[int, ...]:
        """Tensor stride of every level, in voxels: (1, 2, 4, ..., 2**(len(planes)+1))."""
        return tuple(2 ** i for i in range(len(self.planes) + 2))


def paper() -> SparseEncoderConfig:
    """The authors' ResNet14 (14.61 M parameters).

    Capacities fit a 0.6 m workspace at 5 mm with >= 1.4x headroom: 100 k points on a table and three
    boxes occupy ~23 k / 6.5 k / 1.7 k / 450 / 127 / 32 sites per level (experiments/bench/sparse.py).
    The coarse levels cost most (512 channels), so their capacities are the tightest.
    """
    return SparseEncoderConfig()


def small() -> SparseEncoderConfig:
    """Half-width encoder for the default CPU training run, sized to the simulated tasks' clouds.

    With the pipeline's default workspace crop, one expert episode per task occupies at most
    4 485 / 1 565 / 474 / 156 / 53 / 24 sites per level (docs/decisions/data_pipeline.md), so the coarse,
    costly levels keep >= 2x headroom and the tokens are the first 64 stride-32 sites.
    """
    return SparseEncoderConfig(out_channels=256, planes=(32, 64, 128, 256),
                               capacity=(8192, 4096, 1024, 320, 128, 64), max_tokens=64)


def tiny() -> SparseEncoderConfig:
    """Few channels and small capacities for tests (seconds on a 2-core CPU)."""
    return SparseEncoderConfig(out_channels=16, planes=(8, 8, 16, 16), capacity=(512, 256, 128, 64, 32, 16),
                               max_tokens=16)


PRESETS = {"paper": paper, "small": small, "tiny": tiny}


def sparse_encoder_preset(name: str) -> SparseEncoderConfig:
    """Preset by name ("paper", "small", "tiny")."""
    return lookup_preset(PRESETS, name, "sparse encoder")


class SparseHierarchy(NamedTuple):
    """Coordinates and kernel maps of every level, computed from coordinates alone."""

    levels: tuple[SparseSites, ...]   # one per stride in cfg.strides
    num_sites: tuple[jax.Array, ...]  # (B,) int32 distinct sites per level before truncation
    stem_map: jax.Array               # (B, M0, 27) submanifold k3 at stride 1
    pool_map: jax.Array               # (B, M1, 8) k2 s2 sum-pool, stride 1 -> 2
    strided_maps: tuple[jax.Array, ...]  # per block (B, M_out, 27), k3 s2
    exact_maps: tuple[jax.Array, ...]    # per block (B, M_out, 1), 1x1 s2 exact site
    subm_maps: tuple[jax.Array, ...]     # per block (B, M_out, 27), submanifold k3 at the block's stride


def _level_capacities(cfg: SparseEncoderConfig, num_points: int) -> list[int]:
    capacities, previous = [], max(num_points, 1)
    for cap in cfg.capacity:
        previous = min(cap, previous)
        capacities.append(previous)
    return capacities


def sparse_hierarchy(cfg: SparseEncoderConfig, voxels: SparseSites, num_voxels: jax.Array) -> SparseHierarchy:
    """All site levels and kernel maps above the stride-1 voxels (jittable)."""
    capacities = _level_capacities(cfg, voxels.keys.shape[1])
    strides, method = cfg.strides, cfg.kernel_map_search
    levels, num_sites = [voxels], [num_voxels]
    for stride, cap in zip(strides[1:], capacities[1:]):
        sites, count = downsample_sites(levels[-1], stride, cap)
        levels.append(sites)
        num_sites.append(count)
    strided, exact, subm = [], [], []
    for i in range(1, len(strides) - 1):
        source, target = levels[i], levels[i + 1]
        strided.append(neighbour_map(source, target, 3, strides[i], method=method))
        exact.append(exact_site_map(source, target, method=method))
        subm.append(neighbour_map(target, target, 3, strides[i + 1], method=method))
    return SparseHierarchy(
        levels=tuple(levels), num_sites=tuple(num_sites),
        stem_map=neighbour_map(levels[0], levels[0], 3, 1, method=method),
        pool_map=neighbour_map(levels[0], levels[1], 2, 1, method=method),
        strided_maps=tuple(strided), exact_maps=tuple(exact), subm_maps=tuple(subm))


def init_sparse_encoder(key: jax.Array, cfg: SparseEncoderConfig) -> tuple[dict, dict]:
    """-> (params, state). Conv weights (K, C_in, C_out) uniform(+-1/sqrt(C_in*K)); BN scale 1, bias 0."""
    keys = iter(jax.random.split(key, 3 * len(cfg.planes) + 2))
    params, state = {"conv1": init_sparse_conv(next(keys), cfg.in_channels, cfg.planes[0], 27)}, {}
    params["bn1"], state["bn1"] = init_batch_norm(cfg.planes[0])
    c_in = cfg.planes[0]
    for i, planes in enumerate(cfg.planes):
        block, block_state = {}, {}
        block["conv1"] = init_sparse_conv(next(keys), c_in, planes, 27)
        block["bn1"], block_state["bn1"] = init_batch_norm(planes)
        block["conv2"] = init_sparse_conv(next(keys), planes, planes, 27)
        block["bn2"], block_state["bn2"] = init_batch_norm(planes)
        ds_bn, ds_state = init_batch_norm(planes)
        block["downsample"] = {"conv": init_sparse_conv(next(keys), c_in, planes, 1), "bn": ds_bn}
        block_state["downsample"] = {"bn": ds_state}
        params[f"layer{i + 1}"], state[f"layer{i + 1}"] = block, block_state
        c_in = planes
    params["final"] = init_sparse_conv(next(keys), c_in, cfg.out_channels, 1, bias=True)
    return params, state


def _bn(params, state, x, valid, *, train, momentum):
    y, new_state = batch_norm(params, state, x, train=train, mask=valid, momentum=momentum)
    return jnp.where(valid[..., None], y, 0.0), new_state


def _basic_block(params, state, x, hier: SparseHierarchy, i: int, cfg, train):
    valid = hier.levels[i + 2].valid
    momentum = cfg.bn_momentum
    new_state = {}
    out = sparse_conv(params["conv1"], x, hier.strided_maps[i], valid)
    out, new_state["bn1"] = _bn(params["bn1"], state["bn1"], out, valid, train=train, momentum=momentum)
    out = jax.nn.relu(out)
    out = sparse_conv(params["conv2"], out, hier.subm_maps[i], valid)
    out, new_state["bn2"] = _bn(params["bn2"], state["bn2"], out, valid, train=train, momentum=momentum)
    residual = sparse_conv(params["downsample"]["conv"], x, hier.exact_maps[i], valid)
    residual, ds_state = _bn(params["downsample"]["bn"], state["downsample"]["bn"], residual, valid,
                             train=train, momentum=momentum)
    new_state["downsample"] = {"bn": ds_state}
    return jax.nn.relu(out + residual), new_state


def sparse_encoder_voxels(params: dict, state: dict, cfg: SparseEncoderConfig, voxels: SparseSites,
                          voxel_feats: jax.Array, num_voxels: jax.Array, *, train: bool):
    """Network on already voxelized input: -> (SparseSites at the last stride, feats (B, M, out), new_state)."""
    hier = sparse_hierarchy(cfg, voxels, num_voxels)
    new_state = {}
    valid0 = hier.levels[0].valid
    h = sparse_conv(params["conv1"], voxel_feats, hier.stem_map, valid0)
    h, new_state["bn1"] = _bn(params["bn1"], state["bn1"], h, valid0, train=train, momentum=cfg.bn1_momentum)
    h = sum_pool(jax.nn.relu(h), hier.pool_map, hier.levels[1].valid)
    for i in range(len(cfg.planes)):
        name = f"layer{i + 1}"
        h, new_state[name] = _basic_block(params[name], state[name], h, hier, i, cfg, train)
    last = hier.levels[-1]
    return last, linear_sites(params["final"], h, last.valid), new_state


def sparse_encoder(params: dict, state: dict, cfg: SparseEncoderConfig, xyz: jax.Array, feats: jax.Array,
                   mask: jax.Array, *, train: bool):
    """Point clouds -> voxel tokens at stride 2**(len(planes)+1) (32 at paper size).

    xyz: (B, N, 3) float32 metres, camera frame; feats: (B, N, in_channels) float32; mask: (B, N) bool.
    Returns ``(tokens (B, max_tokens, out_channels) float32, token_coords (B, max_tokens, 3) int32 in
    original voxel units (multiples of the last stride), token_valid (B, max_tokens) bool, new_state)``.
    Tokens are in lexicographic (x, y, z) order; padding tokens are 0 with coordinates 0.
    """
    check_array("feats", feats, (None, None, cfg.in_channels), finite=False, dtype_kind="f")
    voxels, voxel_feats, stats = voxelize(xyz, feats, mask, capacity=cfg.capacity[0], voxel_size=cfg.voxel_size,
                                          coord_rounding=cfg.coord_rounding)
    sites, out, new_state = sparse_encoder_voxels(params, state, cfg, voxels, voxel_feats, stats.num_voxels,
                                                  train=train)
    return (*_pad_tokens(out, sites, cfg.max_tokens), new_state)


def _pad_tokens(feats: jax.Array, sites: SparseSites, max_tokens: int):
    """The last level's sites as ``max_tokens`` tokens: all of them (zero-padded) when they fit, else an even
    thinning by the site keys' hash (the rule of ``sites.unique_sites``), kept in key order."""
    num = feats.shape[1]
    if num < max_tokens:
        pad = max_tokens - num
        return (jnp.pad(feats, ((0, 0), (0, pad), (0, 0))), jnp.pad(sites.coords, ((0, 0), (0, pad), (0, 0))),
                jnp.pad(sites.valid, ((0, 0), (0, pad))))
    count = jnp.sum(sites.valid, axis=1, dtype=jnp.int32)
    chosen = sites.valid & kept_by_hash(sites.keys, count[:, None], max_tokens)
    chosen &= jnp.cumsum(chosen, axis=1) <= max_tokens
    order = jnp.argsort(~chosen, axis=1, stable=True)[:, :max_tokens]  # chosen rows first, in key order
    valid = jnp.take_along_axis(chosen, order, axis=1)
    pick = lambda x: jnp.where(valid[..., None], jnp.take_along_axis(x, order[..., None], axis=1), 0)
    return pick(feats), pick(sites.coords), valid


def sparse_site_counts(cfg: SparseEncoderConfig, xyz: jax.Array, mask: jax.Array) -> dict[str, jax.Array]:
    """Diagnostics for sizing capacities: (B,) int32 counts per level and what did not fit.

    Keys: "stride{s}" distinct sites at each level (before truncation), "capacity{s}" the static
    capacity used, "dropped_points" and "out_of_range" from voxelization, "dropped_tokens".
    """
    feats = jnp.zeros(xyz.shape[:2] + (1,), jnp.float32)
    voxels, _, stats = voxelize(xyz, feats, mask, capacity=cfg.capacity[0], voxel_size=cfg.voxel_size,
                                coord_rounding=cfg.coord_rounding)
    hier = sparse_hierarchy(cfg, voxels, stats.num_voxels)
    counts = {}
    for stride, level, num in zip(cfg.strides, hier.levels, hier.num_sites):
        counts[f"stride{stride}"] = num
        counts[f"capacity{stride}"] = jnp.full_like(num, level.keys.shape[1])
    counts["dropped_points"] = stats.num_dropped_points
    counts["out_of_range"] = stats.num_out_of_range
    kept_last = jnp.sum(hier.levels[-1].valid, axis=1, dtype=jnp.int32)
    counts["dropped_tokens"] = jnp.maximum(kept_last - cfg.max_tokens, 0)
    return counts


def capacity_overflows(counts: dict) -> list[str]:
    """Host side: one line per level whose occupied sites exceeded its capacity in some sample of
    ``counts`` (the output of ``sparse_site_counts``), e.g. "stride 1: up to 20490 sites, capacity 8192".
    An overflowing level is thinned evenly (``sites.unique_sites``): the encoder sees fewer sites of the
    whole scene, at a lower density than trained for; the levels above an overflow count only what was
    kept."""
    lines = []
    strides = sorted(int(k[len("stride"):]) for k in counts if k.startswith("stride"))
    for stride in strides:
        most = int(np.max(np.asarray(counts[f"stride{stride}"])))
        capacity = int(np.max(np.asarray(counts[f"capacity{stride}"])))
        if most > capacity:
            lines.append(f"stride {stride}: up to {most} sites, capacity {capacity}")
    return lines


def overflowing_levels(cfg: SparseEncoderConfig, xyz: jax.Array, mask: jax.Array) -> jax.Array:
    """() int32 bitmask of the levels at which some cloud of the batch had more sites than the capacity
    (and so was thinned): bit i for the level of stride ``cfg.strides[i]``, 0 when every level fits. The
    counts of ``sparse_site_counts`` (voxel keys and their sorts; the kernel maps are dead code under jit),
    jittable, for a per-step training metric; ``overflow_strides`` decodes it."""
    counts = sparse_site_counts(cfg, xyz, mask)
    bits = jnp.zeros((), jnp.int32)
    for i, stride in enumerate(cfg.strides):
        over = jnp.max(counts[f"stride{stride}"]) > jnp.max(counts[f"capacity{stride}"])
        bits = bits | (over.astype(jnp.int32) << i)
    return bits


def overflow_strides(cfg: SparseEncoderConfig, bits) -> list[int]:
    """Host side: the strides whose bit is set in an ``overflowing_levels`` mask."""
    return [stride for i, stride in enumerate(cfg.strides) if int(bits) >> i & 1]
