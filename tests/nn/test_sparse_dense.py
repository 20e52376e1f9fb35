"""Sparse conv, pooling and the whole ResNet14 encoder against a dense reference.

The reference puts the same occupied voxels on a dense grid (origin a multiple of the coarsest
stride, so every level aligns), runs ``lax.conv_general_dilated`` and masks the outputs to the active
sites, which it computes independently with numpy (floor, np.unique, the hash thinning of a full level).
"""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from jax import lax

import nn_numpy_reference as ref

from foarjax.nn.sparse import kernel_map
from foarjax.nn.sparse import (SparseEncoderConfig, init_sparse_encoder, neighbour_map, exact_site_map, sparse_conv,
                               sparse_encoder, sparse_encoder_preset, sparse_hierarchy, sum_pool, voxelize)

VOXEL = 0.01
GRID_ORIGIN = -32  # voxels; the test clouds stay inside [-32, 32) so a 64^3 grid holds them
GRID_SIZE = 64
DIMS = ("NDHWC", "DHWIO", "NDHWC")


def tiny_config():
    return dataclasses.replace(sparse_encoder_preset("tiny"), voxel_size=VOXEL)


def make_cloud(rng, batch, num):
    """Points on a tilted plane and a box surface plus scattered points, with duplicates, spanning 0."""
    kind = rng.integers(0, 3, (batch, num))
    uv = rng.uniform(-0.28, 0.28, (batch, num, 2))
    plane = np.stack([uv[..., 0], uv[..., 1], 0.3 * uv[..., 0] - 0.05], -1)
    box = np.stack([uv[..., 0] * 0.5, np.full_like(uv[..., 0], 0.1), uv[..., 1] * 0.5], -1)
    scattered = rng.uniform(-0.3, 0.3, (batch, num, 3))
    xyz = np.select([kind[..., None] == 0, kind[..., None] == 1], [plane, box], scattered)
    dup = rng.uniform(size=(batch, num)) < 0.2
    xyz = np.where(dup[..., None], np.roll(xyz, 1, axis=1), xyz)
    return xyz.astype(np.float32)


def numpy_levels(xyz, mask, capacities, strides):
    """Per sample, the sorted active coordinates of every level (thinned to the capacities)."""
    levels = []
    for b in range(xyz.shape[0]):
        coords = np.floor(xyz[b][mask[b]].astype(np.float64) / VOXEL).astype(np.int64)
        per_level, previous = [], coords
        for stride, cap in zip(strides, capacities):
            floored = np.floor_divide(previous, stride) * stride
            unique = np.unique(floored, axis=0) if len(floored) else np.zeros((0, 3), np.int64)
            previous = unique[ref.thin_sites(unique, cap)]
            per_level.append(previous)
        levels.append(per_level)
    return [[levels[b][lvl] for b in range(len(levels))] for lvl in range(len(strides))]


def grid_index(coords, stride):
    return tuple(((coords - GRID_ORIGIN) // stride).T)


def occupancy(coords_per_sample, stride):
    n = GRID_SIZE // stride
    occ = np.zeros((len(coords_per_sample), n, n, n), bool)
    for b, coords in enumerate(coords_per_sample):
        occ[(b,) + grid_index(coords, stride)] = True
    return occ


def to_grid(values_per_sample, coords_per_sample, stride):
    n = GRID_SIZE // stride
    grid = np.zeros((len(coords_per_sample), n, n, n, values_per_sample[0].shape[-1]), np.float32)
    for b, (values, coords) in enumerate(zip(values_per_sample, coords_per_sample)):
        grid[(b,) + grid_index(coords, stride)] = values
    return jnp.asarray(grid)


def from_grid(grid, coords, stride, b):
    return grid[(b,) + grid_index(coords, stride)]


def dense_conv(x, w, stride, padding):
    k = round(w.shape[0] ** (1 / 3))
    kernel = w.reshape(k, k, k, w.shape[1], w.shape[2])
    return lax.conv_general_dilated(x, kernel, (stride,) * 3, padding, dimension_numbers=DIMS)


def dense_pool(x):
    c = x.shape[-1]
    ones = jnp.ones((2, 2, 2, 1, c), x.dtype)
    return lax.conv_general_dilated(x, ones, (2, 2, 2), "VALID", dimension_numbers=DIMS, feature_group_count=c)


def sparse_values(feats, sites, b):
    valid = np.asarray(sites.valid[b])
    return np.asarray(feats[b])[valid], np.asarray(sites.coords[b])[valid]


@pytest.fixture(scope="module")
def cloud_and_hierarchy():
    cfg = tiny_config()
    rng = np.random.default_rng(11)
    xyz = make_cloud(rng, 2, 300)
    mask = rng.uniform(size=(2, 300)) < 0.9
    feats = np.zeros((2, 300, 1), np.float32)
    voxels, _, stats = voxelize(xyz, feats, mask, capacity=cfg.capacity[0], voxel_size=VOXEL)
    hier = jax.jit(lambda v, n: sparse_hierarchy(cfg, v, n))(voxels, stats.num_voxels)
    caps = [lvl.keys.shape[1] for lvl in hier.levels]
    return cfg, hier, numpy_levels(xyz, mask, caps, cfg.strides)


def test_site_levels_match_numpy(cloud_and_hierarchy):
    cfg, hier, ref_levels = cloud_and_hierarchy
    overflowed = False
    for level, ref, num in zip(hier.levels, ref_levels, hier.num_sites):
        for b in range(2):
            valid = np.asarray(level.valid[b])
            np.testing.assert_array_equal(np.asarray(level.coords[b])[valid], ref[b])
            assert valid[:len(ref[b])].all()
            overflowed |= int(num[b]) > level.keys.shape[1]
    assert overflowed, "the test cloud should overflow at least one level's capacity"


def random_feats(rng, sites, channels):
    """Random features on valid rows and large garbage on padding rows (must never be read)."""
    values = rng.normal(size=sites.valid.shape + (channels,)).astype(np.float32)
    return jnp.asarray(np.where(np.asarray(sites.valid)[..., None], values, 1e6))


@pytest.mark.parametrize("level", [0, 2, 4])
def test_submanifold_conv_matches_dense(cloud_and_hierarchy, level):
    _, hier, ref_levels = cloud_and_hierarchy
    rng = np.random.default_rng(level)
    sites, stride = hier.levels[level], 2 ** level
    feats = random_feats(rng, sites, 3)
    w = jnp.asarray(rng.normal(size=(27, 3, 5)).astype(np.float32))
    out = jax.jit(sparse_conv)({"w": w}, feats, neighbour_map(sites, sites, 3, stride), sites.valid)
    values = [sparse_values(feats, sites, b)[0] for b in range(2)]
    dense = dense_conv(to_grid(values, ref_levels[level], stride), w, 1, "SAME")
    for b in range(2):
        got, coords = sparse_values(out, sites, b)
        np.testing.assert_allclose(got, from_grid(dense, coords, stride, b), rtol=1e-4, atol=1e-4)
    assert np.all(np.asarray(out)[~np.asarray(sites.valid)] == 0)


@pytest.mark.parametrize("method", ["scan", "scan_unrolled", "sort", "bisect_flat", None])
def test_neighbour_map_same_for_every_search_method(cloud_and_hierarchy, method):
    """Each search method gives the map a dictionary of the active coordinates gives."""
    _, hier, _ = cloud_and_hierarchy
    sites, stride = hier.levels[1], 2
    assert kernel_map.search_method(method) == (method or "scan")  # the CPU's choice
    got = np.asarray(jax.jit(lambda s: neighbour_map(s, s, 3, stride, method=method))(sites))
    offsets = kernel_map.kernel_offsets(3) * stride
    num_in = sites.keys.shape[1]
    for b in range(2):
        coords, valid = np.asarray(sites.coords[b]), np.asarray(sites.valid[b])
        row_of = {tuple(c): i for i, c in enumerate(coords) if valid[i]}
        want = np.array([[row_of.get(tuple(c + o), num_in) if valid[m] else num_in for o in offsets]
                         for m, c in enumerate(coords)])
        np.testing.assert_array_equal(got[b], want)
    assert (got < num_in).sum() > int(np.asarray(sites.valid).sum())  # neighbours beyond the centre found


@pytest.mark.parametrize("n", [1, 2, 3, 7, 8, 9, 64, 100])
def test_count_below_equals_numpy_searchsorted_left(n):
    """Per row, the flat bisection gives numpy's leftmost insertion index: duplicates, the sentinel
    padding, queries below all keys, equal to the last key and above every key."""
    rng = np.random.default_rng(n)
    rows = 3
    keys = np.sort(rng.integers(0, 50, size=(rows, n)).astype(np.uint32), axis=1)
    keys[0, n // 2:] = kernel_map.SENTINEL_KEY  # a padded row
    queries = np.concatenate([rng.integers(0, 55, size=(rows, 40)).astype(np.uint32), keys[:, :3],
                              np.full((rows, 2), kernel_map.SENTINEL_KEY, np.uint32),
                              np.zeros((rows, 1), np.uint32)], axis=1)
    got = np.asarray(jax.jit(kernel_map.count_below)(jnp.asarray(keys), jnp.asarray(queries)))
    want = np.stack([np.searchsorted(keys[b], queries[b], side="left") for b in range(rows)])
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.int32


def test_unknown_search_method_is_named():
    with pytest.raises(ValueError, match="unknown kernel-map search method 'binary' .from the config's"):
        kernel_map.search_method("binary")
    with pytest.raises(ValueError, match="unknown kernel-map search method 'binary'"):
        SparseEncoderConfig(kernel_map_search="binary")


def test_search_method_from_config_then_backend(monkeypatch):
    """The config's method wins, else the backend's; no environment or module global reaches a trace."""
    assert not hasattr(kernel_map, "SEARCH_METHOD")
    monkeypatch.setenv("FOARJAX_KERNEL_MAP_SEARCH", "bisect_flat")  # read by the trainer's configs only
    assert kernel_map.search_method(None) == "scan"  # the CPU's choice
    assert kernel_map.search_method("sort") == "sort"


def test_encoder_config_chooses_the_search_method(cloud_and_hierarchy):
    """``kernel_map_search`` reaches every kernel map of the hierarchy: "scan" searches in loops (a
    ``scan`` or ``while`` primitive), the unrolled "bisect_flat" in none; both give the same maps."""
    cfg, hier, _ = cloud_and_hierarchy
    voxels, num_voxels = hier.levels[0], hier.num_sites[0]  # the stride-1 level is the voxelization's
    hierarchies, loops = {}, {}
    for method in ("scan", "bisect_flat"):
        method_cfg = dataclasses.replace(cfg, kernel_map_search=method)
        jaxpr = jax.make_jaxpr(lambda v, n: sparse_hierarchy(method_cfg, v, n))(voxels, num_voxels)
        loops[method] = str(jaxpr).count("while[") + str(jaxpr).count("scan[")
        hierarchies[method] = jax.jit(lambda v, n: sparse_hierarchy(method_cfg, v, n))(voxels, num_voxels)
    assert loops["bisect_flat"] == 0 < loops["scan"]
    for scan_map, bisect_map in zip(jax.tree_util.tree_leaves(hierarchies["scan"]),
                                    jax.tree_util.tree_leaves(hierarchies["bisect_flat"])):
        np.testing.assert_array_equal(np.asarray(scan_map), np.asarray(bisect_map))


@pytest.mark.parametrize("level", [1, 3])
def test_strided_and_exact_site_conv_match_dense(cloud_and_hierarchy, level):
    _, hier, ref_levels = cloud_and_hierarchy
    rng = np.random.default_rng(10 + level)
    source, target, stride = hier.levels[level], hier.levels[level + 1], 2 ** level
    feats = random_feats(rng, source, 4)
    w3 = jnp.asarray(rng.normal(size=(27, 4, 6)).astype(np.float32))
    w1 = jnp.asarray(rng.normal(size=(1, 4, 6)).astype(np.float32))
    strided = sparse_conv({"w": w3}, feats, neighbour_map(source, target, 3, stride), target.valid)
    exact = sparse_conv({"w": w1}, feats, exact_site_map(source, target), target.valid)
    grid = to_grid([sparse_values(feats, source, b)[0] for b in range(2)], ref_levels[level], stride)
    dense_strided = dense_conv(grid, w3, 2, ((1, 1),) * 3)
    dense_exact = dense_conv(grid, w1, 2, "VALID")
    # Some output sites have no input exactly at their coordinate: the exact-site conv gives 0 there.
    has_exact_input = False
    for b in range(2):
        got, coords = sparse_values(strided, target, b)
        np.testing.assert_allclose(got, from_grid(dense_strided, coords, 2 * stride, b), rtol=1e-4, atol=1e-4)
        got, coords = sparse_values(exact, target, b)
        np.testing.assert_allclose(got, from_grid(dense_exact, coords, 2 * stride, b), rtol=1e-4, atol=1e-4)
        has_exact_input |= bool(np.any(np.all(got == 0, axis=-1)))
    assert has_exact_input


def test_sum_pool_matches_dense(cloud_and_hierarchy):
    _, hier, ref_levels = cloud_and_hierarchy
    rng = np.random.default_rng(20)
    source, target = hier.levels[0], hier.levels[1]
    feats = random_feats(rng, source, 3)
    out = sum_pool(feats, hier.pool_map, target.valid)
    dense = dense_pool(to_grid([sparse_values(feats, source, b)[0] for b in range(2)], ref_levels[0], 1))
    for b in range(2):
        got, coords = sparse_values(out, target, b)
        np.testing.assert_allclose(got, from_grid(dense, coords, 2, b), rtol=1e-4, atol=1e-4)


def dense_bn(params, state, x, occ, train, momentum, eps=1e-5):
    """Reference BatchNorm1d over occupied cells (biased var to normalise, unbiased for running stats)."""
    if not train:
        y = (x - state["mean"]) / jnp.sqrt(state["var"] + eps) * params["scale"] + params["bias"]
        return y * occ[..., None], state
    w = occ[..., None].astype(x.dtype)
    count = jnp.maximum(jnp.sum(occ), 1).astype(x.dtype)
    mean = jnp.sum(x * w, axis=(0, 1, 2, 3)) / count
    var = jnp.sum(((x - mean) * w) ** 2, axis=(0, 1, 2, 3)) / count
    y = (x - mean) / jnp.sqrt(var + eps) * params["scale"] + params["bias"]
    new_state = {"mean": (1 - momentum) * state["mean"] + momentum * mean,
                 "var": (1 - momentum) * state["var"] + momentum * var * count / jnp.maximum(count - 1, 1)}
    return y * occ[..., None], new_state


def dense_encoder(params, state, cfg, grid0, occs, train):
    masked = lambda x, occ: x * occ[..., None]
    new_state = {}
    h = masked(dense_conv(grid0, params["conv1"]["w"], 1, "SAME"), occs[0])
    h, new_state["bn1"] = dense_bn(params["bn1"], state["bn1"], h, occs[0], train, cfg.bn1_momentum)
    h = masked(dense_pool(jax.nn.relu(h)), occs[1])
    for i in range(len(cfg.planes)):
        p, s, occ, ns = params[f"layer{i + 1}"], state[f"layer{i + 1}"], occs[i + 2], {}
        out = masked(dense_conv(h, p["conv1"]["w"], 2, ((1, 1),) * 3), occ)
        out, ns["bn1"] = dense_bn(p["bn1"], s["bn1"], out, occ, train, cfg.bn_momentum)
        out = masked(dense_conv(jax.nn.relu(out), p["conv2"]["w"], 1, "SAME"), occ)
        out, ns["bn2"] = dense_bn(p["bn2"], s["bn2"], out, occ, train, cfg.bn_momentum)
        res = masked(dense_conv(h, p["downsample"]["conv"]["w"], 2, "VALID"), occ)
        res, bn_state = dense_bn(p["downsample"]["bn"], s["downsample"]["bn"], res, occ, train, cfg.bn_momentum)
        ns["downsample"] = {"bn": bn_state}
        h = jax.nn.relu(out + res)
        new_state[f"layer{i + 1}"] = ns
    final = params["final"]
    return masked(h @ final["w"][0] + final["b"], occs[-1]), new_state


def randomized_bn(tree, rng):
    """BN scale/bias and running stats away from their init, so eval mode is a real test."""
    def visit(path, leaf):
        name = path[-1].key
        if name in ("scale", "var"):
            return jnp.asarray(rng.uniform(0.5, 1.5, leaf.shape).astype(np.float32))
        if name in ("bias", "mean"):
            return jnp.asarray(rng.normal(0, 0.3, leaf.shape).astype(np.float32))
        return leaf
    return jax.tree_util.tree_map_with_path(visit, tree)


ENCODER_BATCH, ENCODER_POINTS = 3, 250


def encoder_config():
    """tiny, with fewer tokens than the 8 stride-32 cells the test grid can hold, so truncation is tested."""
    return dataclasses.replace(tiny_config(), max_tokens=6)


def weighted_token_sum(params, state, xyz, feats, mask, weights, train):
    tokens, coords, valid, new_state = sparse_encoder(params, state, encoder_config(), xyz, feats, mask, train=train)
    return jnp.sum(tokens * weights), (tokens, coords, valid, new_state)


# One compiled forward+backward per mode, shared by every test below (compiles dominate CPU test time).
encoder_value_and_grad = jax.jit(jax.value_and_grad(weighted_token_sum, has_aux=True), static_argnames="train")


def reference_inputs(xyz, feats, mask, cfg):
    """Dense stride-1 grid of numpy voxel means, and occupancy per level from numpy site sets."""
    caps = [min(c, xyz.shape[1]) for c in cfg.capacity]
    caps = [min(caps[: i + 1]) for i in range(len(caps))]
    levels = numpy_levels(xyz, mask, caps, cfg.strides)
    voxel_means = []
    for b in range(xyz.shape[0]):
        coords = np.floor(xyz[b][mask[b]].astype(np.float64) / VOXEL).astype(np.int64).reshape(-1, 3)
        unique, inverse = np.unique(coords, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        sums = np.zeros((len(unique), feats.shape[-1]))
        np.add.at(sums, inverse, feats[b][mask[b]])
        counts = np.maximum(np.bincount(inverse, minlength=len(unique)), 1)
        voxel_means.append((sums / counts[:, None])[ref.thin_sites(unique, caps[0])])
    grid0 = to_grid(voxel_means, levels[0], 1)
    occs = [jnp.asarray(occupancy(levels[i], s)) for i, s in enumerate(cfg.strides)]
    return levels, grid0, occs


@pytest.mark.parametrize("train", [False, True])
def test_encoder_matches_dense_reference(train):
    cfg = encoder_config()
    rng = np.random.default_rng(30 + train)
    batch, num = ENCODER_BATCH, ENCODER_POINTS
    xyz = make_cloud(rng, batch, num)
    feats = rng.normal(size=(batch, num, 6)).astype(np.float32)
    mask = rng.uniform(size=(batch, num)) < 0.85
    mask[2] = False  # an empty cloud inside the batch
    params, state = init_sparse_encoder(jax.random.key(3), cfg)
    params, state = randomized_bn(params, rng), randomized_bn(state, rng)
    weights = rng.normal(size=(batch, cfg.max_tokens, cfg.out_channels)).astype(np.float32)

    (_, (tokens, token_coords, token_valid, new_state)), grad = encoder_value_and_grad(
        params, state, xyz, feats, mask, weights, train=train)

    levels, grid0, occs = reference_inputs(xyz, feats, mask, cfg)
    last = [levels[-1][b][ref.thin_sites(levels[-1][b], cfg.max_tokens)] for b in range(batch)]
    last_index = [grid_index(c, cfg.strides[-1]) for c in last]

    @jax.jit
    def reference(p, grid0, occs):
        final, ref_state = dense_encoder(p, state, cfg, grid0, occs, train)
        toks = [final[(b,) + last_index[b]] for b in range(batch)]
        loss = sum(jnp.sum(t * weights[b, : len(t)]) for b, t in enumerate(toks))
        return loss, (toks, ref_state)

    (_, (ref_tokens, ref_state)), ref_grad = jax.value_and_grad(reference, has_aux=True)(params, grid0, occs)
    truncated = False
    for b in range(batch):
        n = len(last[b])
        truncated |= len(levels[-1][b]) > cfg.max_tokens
        assert np.asarray(token_valid[b, :n]).all() and not np.asarray(token_valid[b, n:]).any()
        np.testing.assert_array_equal(np.asarray(token_coords[b, :n]), last[b])
        np.testing.assert_allclose(np.asarray(tokens[b, :n]), ref_tokens[b], rtol=1e-3, atol=2e-4)
        np.testing.assert_array_equal(np.asarray(tokens[b, n:]), 0)
    assert truncated, "the test clouds should have more stride-32 sites than max_tokens"
    assert not np.asarray(token_valid[2]).any() and np.isfinite(np.asarray(tokens)).all()
    assert np.asarray(token_coords % 32 == 0).all()
    jax.tree.map(lambda a, r: np.testing.assert_allclose(a, r, rtol=1e-3, atol=1e-4), new_state, ref_state)
    jax.tree.map(lambda g, r: np.testing.assert_allclose(g, r, rtol=2e-3, atol=2e-4), grad, ref_grad)


def test_all_empty_batch_is_finite():
    cfg = encoder_config()
    params, state = init_sparse_encoder(jax.random.key(0), cfg)
    rng = np.random.default_rng(40)
    xyz = make_cloud(rng, ENCODER_BATCH, ENCODER_POINTS)
    xyz[0, :5] = np.nan  # padding may hold NaN (missing depth)
    feats = rng.normal(size=xyz.shape[:2] + (6,)).astype(np.float32)
    weights = np.ones((ENCODER_BATCH, cfg.max_tokens, cfg.out_channels), np.float32)
    mask = np.zeros(xyz.shape[:2], bool)
    (_, (tokens, _, valid, new_state)), grad = encoder_value_and_grad(
        params, state, xyz, feats, mask, weights, train=True)
    assert not np.asarray(valid).any() and np.all(np.asarray(tokens) == 0)
    jax.tree.map(np.testing.assert_array_equal, new_state, state)  # no valid voxels: running stats kept
    assert all(np.isfinite(np.asarray(x)).all() for x in jax.tree.leaves(grad))


def test_paper_preset_param_count_and_init():
    cfg = sparse_encoder_preset("paper")
    params, state = jax.eval_shape(lambda: init_sparse_encoder(jax.random.key(0), cfg))
    assert sum(x.size for x in jax.tree.leaves(params)) == 14_610_816  # 14.61 M, as ME's ResNet14
    assert params["layer4"]["conv2"]["w"].shape == (27, 512, 512)
    assert params["layer4"]["downsample"]["conv"]["w"].shape == (1, 256, 512)
    assert set(state["layer1"]) == {"bn1", "bn2", "downsample"}
    tiny_params, _ = init_sparse_encoder(jax.random.key(1), sparse_encoder_preset("tiny"))
    w = np.asarray(tiny_params["layer2"]["conv1"]["w"])  # (27, 8, 8)
    bound = 1 / np.sqrt(8 * 27)
    assert np.abs(w).max() <= bound and np.abs(w).max() > 0.9 * bound
    assert np.abs(np.asarray(tiny_params["final"]["b"])).max() <= 1 / np.sqrt(16)


def test_bad_config_and_inputs_raise():
    with pytest.raises(ValueError, match="capacity"):
        dataclasses.replace(sparse_encoder_preset("tiny"), capacity=(8, 8))
    with pytest.raises(ValueError, match="preset"):
        sparse_encoder_preset("huge")
    cfg = sparse_encoder_preset("tiny")
    params, state = init_sparse_encoder(jax.random.key(0), cfg)
    with pytest.raises(ValueError, match="feats"):
        sparse_encoder(params, state, cfg, np.zeros((1, 4, 3), np.float32), np.zeros((1, 4, 5), np.float32),
                       np.ones((1, 4), bool), train=False)
