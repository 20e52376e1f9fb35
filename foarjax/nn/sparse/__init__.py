"""Sparse point-cloud encoder: voxel hashing, kernel maps, sparse convolution, ResNet14."""

from foarjax.nn.sparse.conv import init_sparse_conv, linear_sites, sparse_conv, sum_pool
from foarjax.nn.sparse.kernel_map import exact_site_map, kernel_offsets, lookup_rows, neighbour_map
from foarjax.nn.sparse.resnet14 import (PRESETS, SparseEncoderConfig, SparseHierarchy, capacity_overflows,
                                        init_sparse_encoder, overflow_strides, overflowing_levels,
                                        sparse_encoder, sparse_encoder_preset, sparse_encoder_voxels,
                                        sparse_hierarchy, sparse_site_counts)
from foarjax.nn.sparse.sites import SENTINEL_KEY, SparseSites, decode_keys, downsample_sites, encode_keys
from foarjax.nn.sparse.voxelize import VoxelizeStats, voxel_coordinates, voxelize
