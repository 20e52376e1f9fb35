"""Voxelization and key hashing against an independent numpy float64 reference (and open3d's voxel grid)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import nn_numpy_reference as ref
from foarjax.nn.sparse import SENTINEL_KEY, decode_keys, encode_keys, voxelize


def reference_voxelize(xyz, feats, mask, voxel_size, capacity, rounding="floor"):
    """numpy float64: per sample, sorted unique voxel coords (thinned to ``capacity``) and mean features."""
    out = []
    for b in range(xyz.shape[0]):
        pts = xyz[b][mask[b]].astype(np.float64) / voxel_size
        coords = (np.floor(pts) if rounding == "floor" else np.trunc(pts)).astype(np.int64)
        if len(coords) == 0:
            out.append((np.zeros((0, 3), np.int64), np.zeros((0, feats.shape[-1]))))
            continue
        unique, inverse = np.unique(coords, axis=0, return_inverse=True)
        inverse = inverse.reshape(-1)
        sums = np.zeros((len(unique), feats.shape[-1]))
        np.add.at(sums, inverse, feats[b][mask[b]].astype(np.float64))
        means = sums / np.bincount(inverse)[:, None]
        keep = ref.thin_sites(unique, capacity)
        out.append((unique[keep], means[keep]))
    return out


def cloud(rng, batch, num, spread, voxel, duplicate_fraction=0.3):
    """Points near voxel centres (away from boundaries, so float32 and float64 agree), with duplicates."""
    centres = rng.integers(-spread, spread, (batch, num, 3))
    xyz = (centres + 0.5 + rng.uniform(-0.4, 0.4, (batch, num, 3))) * voxel
    dup = rng.uniform(size=(batch, num)) < duplicate_fraction
    source = rng.integers(0, num, (batch, num))
    xyz = np.where(dup[..., None], np.take_along_axis(xyz, source[..., None], axis=1), xyz)
    return xyz.astype(np.float32)


def check_against_reference(sites, voxel_feats, ref):
    for b, (coords, means) in enumerate(ref):
        n = len(coords)
        valid = np.asarray(sites.valid[b])
        assert valid[:n].all() and not valid[n:].any()
        np.testing.assert_array_equal(np.asarray(sites.coords[b, :n]), coords)
        np.testing.assert_array_equal(np.asarray(sites.coords[b, n:]), 0)
        np.testing.assert_allclose(np.asarray(voxel_feats[b, :n]), means, rtol=1e-5, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(voxel_feats[b, n:]), 0)
        keys = np.asarray(sites.keys[b]).astype(np.int64)
        assert np.all(np.diff(keys[:n]) > 0) and np.all(keys[n:] == SENTINEL_KEY)


@pytest.mark.parametrize("rounding", ["floor", "trunc"])
def test_voxelize_matches_numpy(rounding):
    rng = np.random.default_rng(1 if rounding == "floor" else 2)
    voxel = 0.005
    xyz = cloud(rng, 3, 200, 12, voxel)
    feats = rng.normal(size=(3, 200, 4)).astype(np.float32)
    mask = rng.uniform(size=(3, 200)) < 0.8
    mask[2] = False  # an empty cloud
    xyz[~mask] = np.nan  # padding may hold anything
    fn = jax.jit(lambda x, f, m: voxelize(x, f, m, capacity=180, voxel_size=voxel, coord_rounding=rounding))
    sites, voxel_feats, stats = fn(xyz, feats, mask)
    ref = reference_voxelize(np.nan_to_num(xyz), feats, mask, voxel, 180, rounding)
    check_against_reference(sites, voxel_feats, ref)
    assert np.asarray(stats.num_voxels)[2] == 0 and not np.asarray(sites.valid[2]).any()
    np.testing.assert_array_equal(np.asarray(stats.num_out_of_range), 0)


def test_trunc_merges_the_voxels_around_zero():
    xyz = np.array([[[-0.0026, 0.001, 0.001], [0.0026, 0.001, 0.001], [-0.0074, 0.001, 0.001]]], np.float32)
    feats = np.ones((1, 3, 1), np.float32)
    mask = np.ones((1, 3), bool)
    floor_sites, _, _ = voxelize(xyz, feats, mask, capacity=3, coord_rounding="floor")
    trunc_sites, _, _ = voxelize(xyz, feats, mask, capacity=3, coord_rounding="trunc")
    np.testing.assert_array_equal(np.asarray(floor_sites.coords[0, :3, 0]), [-2, -1, 0])
    np.testing.assert_array_equal(np.asarray(trunc_sites.coords[0, :2, 0]), [-1, 0])
    assert int(trunc_sites.valid.sum()) == 2


def test_capacity_overflow_thins_the_voxels_evenly_and_counts_them():
    rng = np.random.default_rng(3)
    voxel = 0.01
    xyz = cloud(rng, 2, 300, 10, voxel, duplicate_fraction=0.1)
    feats = rng.normal(size=(2, 300, 3)).astype(np.float32)
    mask = np.ones((2, 300), bool)
    capacity = 50
    sites, voxel_feats, stats = voxelize(xyz, feats, mask, capacity=capacity, voxel_size=voxel)
    ref_full = reference_voxelize(xyz, feats, mask, voxel, 10 ** 6)
    ref_kept = reference_voxelize(xyz, feats, mask, voxel, capacity)
    check_against_reference(sites, voxel_feats, ref_kept)
    for b, ((coords, _), (kept_coords, _)) in enumerate(zip(ref_full, ref_kept)):
        assert len(coords) > 4 * capacity  # far over: about 50 - 2 sqrt(50) = 36 sites are kept
        assert capacity - 4 * np.sqrt(capacity) < len(kept_coords) <= capacity
        assert int(stats.num_voxels[b]) == len(coords)
        assert int(stats.num_dropped_voxels[b]) == len(coords) - len(kept_coords)
        point_coords = np.floor(xyz[b].astype(np.float64) / voxel).astype(np.int64)
        kept = {tuple(c) for c in kept_coords}
        dropped_points = sum(tuple(c) not in kept for c in point_coords)
        assert int(stats.num_dropped_points[b]) == dropped_points
        # even thinning, not a slab: the kept sites span (nearly) the whole x range, not its lowest part
        span = np.ptp(coords[:, 0])
        assert np.ptp(kept_coords[:, 0]) >= 0.8 * span
        assert np.mean(kept_coords[:, 0]) == pytest.approx(np.mean(coords[:, 0]), abs=0.2 * span)


def test_a_cloud_that_fits_keeps_every_voxel():
    rng = np.random.default_rng(5)
    xyz = cloud(rng, 1, 60, 3, 0.01, duplicate_fraction=0.0)
    full = reference_voxelize(xyz, np.ones((1, 60, 1), np.float32), np.ones((1, 60), bool), 0.01, 10 ** 6)[0][0]
    sites, _, stats = voxelize(xyz, np.ones((1, 60, 1), np.float32), np.ones((1, 60), bool), capacity=len(full),
                               voxel_size=0.01)
    assert int(np.asarray(sites.valid).sum()) == len(full) and int(stats.num_dropped_voxels[0]) == 0


def test_out_of_range_points_are_dropped_and_counted():
    xyz = np.array([[[0.0, 0.0, 0.0], [3.0, 0.0, 0.0], [0.0, 0.0, 5.0], [0.0, 0.0, 5.2]]], np.float32)
    sites, _, stats = voxelize(xyz, np.ones((1, 4, 2), np.float32), np.ones((1, 4), bool), capacity=4)
    assert int(sites.valid.sum()) == 2 and int(stats.num_out_of_range[0]) == 2


def test_matches_open3d_voxel_grid(o3d):
    rng = np.random.default_rng(4)
    voxel = 0.005
    xyz = cloud(rng, 1, 400, 20, voxel)[0]
    pcd = o3d.geometry.PointCloud()
    pcd.points = o3d.utility.Vector3dVector(xyz.astype(np.float64))
    lower = -1.0  # a multiple of the voxel size, so open3d's grid lines coincide with ours
    grid = o3d.geometry.VoxelGrid.create_from_point_cloud_within_bounds(
        pcd, voxel, np.full(3, lower), np.full(3, 1.0))
    expected = sorted(tuple(int(i) + round(lower / voxel) for i in v.grid_index) for v in grid.get_voxels())
    sites, _, _ = voxelize(xyz[None], np.zeros((1, 400, 1), np.float32), np.ones((1, 400), bool),
                           capacity=400, voxel_size=voxel)
    got = [tuple(c) for c in np.asarray(sites.coords[0])[np.asarray(sites.valid[0])]]
    assert got == expected


def test_keys_round_trip_and_order():
    rng = np.random.default_rng(5)
    coords = np.stack([rng.integers(-512, 512, 500), rng.integers(-512, 512, 500),
                       rng.integers(-1024, 1024, 500)], axis=-1).astype(np.int32)
    keys = encode_keys(jnp.asarray(coords), jnp.ones(500, bool))
    np.testing.assert_array_equal(np.asarray(decode_keys(keys)), coords)
    lex = np.lexsort((coords[:, 2], coords[:, 1], coords[:, 0]))
    np.testing.assert_array_equal(np.argsort(np.asarray(keys), kind="stable"), lex)
    assert np.all(np.asarray(keys) != SENTINEL_KEY)
    out = encode_keys(jnp.asarray([[512, 0, 0], [0, 0, -1025], [0, 0, 0]], jnp.int32), jnp.array([True, True, False]))
    assert np.all(np.asarray(out) == SENTINEL_KEY)


def test_bad_inputs_raise():
    xyz = np.zeros((2, 5, 3), np.float32)
    feats = np.zeros((2, 5, 2), np.float32)
    mask = np.ones((2, 5), bool)
    with pytest.raises(ValueError, match="xyz"):
        voxelize(xyz[..., :2], feats, mask, capacity=4)
    with pytest.raises(ValueError, match="mask"):
        voxelize(xyz, feats, mask.astype(np.float32), capacity=4)
    with pytest.raises(ValueError, match="feats"):
        voxelize(xyz, feats[:1], mask, capacity=4)
    bad = xyz.copy()
    bad[0, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        voxelize(bad, feats, mask, capacity=4)
    with pytest.raises(ValueError, match="coord_rounding"):
        voxelize(xyz, feats, mask, capacity=4, coord_rounding="round")
