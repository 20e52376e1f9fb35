"""Sparse encoder benchmark: ResNet14 forward+backward on realistic clouds, and conv formulation micro-benchmarks.

    python experiments/bench/sparse.py --out sparse.json             # paper preset, 10k/50k/100k points
    python experiments/bench/sparse.py --tiny --out /tmp/sparse.json # seconds on a CPU, checks that it works
    python experiments/bench/sparse.py --preset small --batch 64 --points 12288 --micro-voxels \
        --search-methods scan scan_unrolled --out lookup.json         # kernel-map searchsorted methods

Prints a table and writes JSON (atomically). ``encoder_step`` and ``realistic_clouds`` are importable
by the policy benchmark.
"""

from __future__ import annotations

import argparse
import dataclasses
import statistics
import time

import jax
import jax.numpy as jnp
import numpy as np

from foarjax.common.atomic_io import write_json_atomic
from foarjax.nn.sparse import (init_sparse_encoder, lookup_rows, neighbour_map, sparse_conv, sparse_encoder,
                               sparse_encoder_preset, sparse_site_counts, voxelize)
from foarjax.nn.sparse import kernel_map
from foarjax.nn.sparse.kernel_map import kernel_offsets

IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], np.float32)


def realistic_clouds(seed: int, batch: int, num_points: int, workspace: float = 0.6):
    """Points on a table plane and a few boxes inside a ``workspace``-metre cube seen by a front camera.

    Returns xyz (B, N, 3) float32 metres, camera frame (OpenCV axes, table ~0.8 m away, tilted);
    feats (B, N, 6) = [xyz, ImageNet-normalized rgb]; mask (B, N) bool (5 % invalid, as missing depth).
    """
    rng = np.random.default_rng(seed)
    half = workspace / 2
    xyz = np.empty((batch, num_points, 3), np.float32)
    rgb = np.empty((batch, num_points, 3), np.float32)
    for b in range(batch):
        num_boxes = 3
        surface = rng.choice(num_boxes + 1, num_points, p=[0.55] + [0.45 / num_boxes] * num_boxes)
        pts = np.empty((num_points, 3))
        table = surface == 0
        pts[table] = np.stack([rng.uniform(-half, half, table.sum()), np.zeros(table.sum()),
                               rng.uniform(-half, half, table.sum())], -1)
        for k in range(1, num_boxes + 1):
            sel = np.flatnonzero(surface == k)
            size = rng.uniform(0.04, 0.15, 3)
            centre = np.array([rng.uniform(-half + 0.1, half - 0.1), -size[1] / 2, rng.uniform(-half + 0.1, half - 0.1)])
            face = rng.integers(0, 3, len(sel))  # top face and two faces towards the camera
            local = rng.uniform(-0.5, 0.5, (len(sel), 3)) * size
            local[face == 0, 1] = -size[1] / 2
            local[face == 1, 2] = -size[2] / 2
            local[face == 2, 0] = -size[0] / 2 * np.sign(centre[0] + 1e-9)
            pts[sel] = centre + local
        tilt = np.deg2rad(35)
        rot = np.array([[1, 0, 0], [0, np.cos(tilt), -np.sin(tilt)], [0, np.sin(tilt), np.cos(tilt)]])
        cam = pts @ rot.T + np.array([0.0, 0.15, 0.8])
        cam[:, 2] += rng.normal(0, 0.001, num_points)  # depth noise
        xyz[b] = cam
        rgb[b] = np.where(surface[:, None] == 0, [0.6, 0.5, 0.4], rng.uniform(0, 1, (1, 3))) + rng.normal(0, 0.02, (num_points, 3))
    mask = rng.uniform(size=(batch, num_points)) > 0.05
    feats = np.concatenate([xyz, (np.clip(rgb, 0, 1) - IMAGENET_MEAN) / IMAGENET_STD], -1).astype(np.float32)
    return xyz, feats, mask


def encoder_step(cfg, batch: int, num_points: int, seed: int = 0):
    """A jitted train-mode forward+backward of the encoder and its arguments: ``fn(*args)`` -> (loss, grads)."""
    xyz, feats, mask = realistic_clouds(seed, batch, num_points)
    params, state = init_sparse_encoder(jax.random.key(seed), cfg)

    def loss(params, state, xyz, feats, mask):
        tokens, _, valid, new_state = sparse_encoder(params, state, cfg, xyz, feats, mask, train=True)
        return jnp.sum(jnp.square(tokens) * valid[..., None]), new_state

    fn = jax.jit(jax.value_and_grad(loss, has_aux=True))
    return fn, tuple(jax.device_put(a) for a in (params, state, xyz, feats, mask))


def time_fn(fn, args, repeats: int) -> tuple[float, float]:
    """(first-call seconds incl. compile, median milliseconds of ``repeats`` further calls)."""
    start = time.perf_counter()
    jax.block_until_ready(fn(*args))
    first = time.perf_counter() - start
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        jax.block_until_ready(fn(*args))
        times.append((time.perf_counter() - start) * 1e3)
    return first, statistics.median(times)


def bench_encoder(cfg, batch, num_points, repeats):
    fn, args = encoder_step(cfg, batch, num_points)
    compile_s, step_ms = time_fn(fn, args, repeats)
    fwd = jax.jit(lambda p, s, x, f, m: sparse_encoder(p, s, cfg, x, f, m, train=True))
    _, fwd_ms = time_fn(fwd, args, repeats)
    counts = jax.jit(lambda x, m: sparse_site_counts(cfg, x, m))(args[2], args[4])
    sites = {k: float(np.mean(v)) for k, v in counts.items()}
    return {"batch": batch, "points": num_points, "compile_s": compile_s, "fwd_bwd_ms": step_ms, "fwd_ms": fwd_ms,
            "mean_counts": sites}


def conv_scatter(weight, feats, input_sites, output_sites, stride):
    """Input-major formulation (ME style): per offset, matmul every input row, scatter-add into its output."""
    out = jnp.zeros(output_sites.valid.shape + (weight.shape[-1],), feats.dtype)
    for k, offset in enumerate(kernel_offsets(3) * stride):
        target = lookup_rows(output_sites, input_sites.coords - offset, input_sites.valid)
        contrib = feats @ weight[k]
        out = out + jax.vmap(lambda c, t: jax.ops.segment_sum(c, t, output_sites.valid.shape[1]))(contrib, target)
    return out


def bench_micro(num_voxels, channels, repeats, seed=0):
    """Submanifold k3 conv C->C over one cloud's voxels: gather+matmul vs per-offset matmul+segment_sum."""
    # A 0.6 m workspace holds ~16 k surface voxels at 5 mm; widen it so the cloud fills ``num_voxels``.
    workspace = 0.6 * max(1.0, (num_voxels / 16_000) ** 0.5)
    xyz, _, mask = realistic_clouds(seed, 1, num_voxels * 3, workspace=workspace)
    feats = jnp.asarray(np.random.default_rng(seed).normal(size=(1, num_voxels * 3, channels)).astype(np.float32))
    sites, voxel_feats, stats = jax.jit(lambda x, f, m: voxelize(x, f, m, capacity=num_voxels, voxel_size=0.005))(
        xyz, feats, mask)
    weight = jnp.asarray(np.random.default_rng(seed + 1).normal(size=(27, channels, channels)).astype(np.float32))
    kmap = jax.jit(lambda s: neighbour_map(s, s, 3, 1))(sites)
    gather = jax.jit(lambda w, f, m, v: sparse_conv({"w": w}, f, m, v))
    scatter = jax.jit(lambda w, f, s: conv_scatter(w, f, s, s, 1))
    segsum_ids = jnp.asarray(np.random.default_rng(seed).integers(0, num_voxels, (num_voxels * 5,)), jnp.int32)
    segsum_data = jnp.ones((num_voxels * 5, channels), jnp.float32)
    segsum = jax.jit(lambda d, i: jax.ops.segment_sum(d, i, num_voxels))
    active = int(sites.valid.sum())
    rows = []
    for name, fn, args in [("gather+matmul conv", gather, (weight, voxel_feats, kmap, sites.valid)),
                           ("per-offset matmul+segment_sum conv", scatter, (weight, voxel_feats, sites)),
                           ("kernel map (27 lookups)", jax.jit(lambda s: neighbour_map(s, s, 3, 1)), (sites,)),
                           (f"segment_sum {5 * num_voxels} rows", segsum, (segsum_data, segsum_ids))]:
        _, ms = time_fn(fn, args, repeats)
        rows.append({"op": name, "voxels": active, "channels": channels, "ms": ms})
    # The two formulations must agree (to TF32 matmul precision on GPUs) before their timings mean anything.
    got = np.asarray(gather(weight, voxel_feats, kmap, sites.valid))
    want = np.asarray(scatter(weight, voxel_feats, sites)) * np.asarray(sites.valid)[..., None]
    rel_err = float(np.max(np.abs(got - want)) / max(np.max(np.abs(want)), 1e-12))
    if rel_err > 1e-2:
        raise RuntimeError(f"gather and scatter convolutions disagree: max relative error {rel_err:.2e}")
    return rows

def main(argv=None):
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", required=True, help="JSON output path")
    parser.add_argument("--tiny", action="store_true", help="tiny preset and clouds (a CPU smoke run)")
    parser.add_argument("--preset", default="paper")
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--points", type=int, nargs="+", default=[10_000, 50_000, 100_000])
    parser.add_argument("--micro-voxels", type=int, nargs="*", default=[20_000, 100_000],
                        help="voxel counts of the conv micro-benchmarks (none: skip them)")
    parser.add_argument("--search-methods", nargs="+", default=[None],
                        choices=[None, *kernel_map.SEARCH_METHODS],
                        help="kernel-map search methods, one encoder run each (default: the backend's choice)")
    parser.add_argument("--repeats", type=int, default=10)
    args = parser.parse_args(argv)
    cfg = sparse_encoder_preset("tiny" if args.tiny else args.preset)
    if args.tiny:
        args.batch, args.points, args.micro_voxels, args.repeats = 2, [1000, 3000], [2000], 2
        cfg = dataclasses.replace(cfg, capacity=(4096, 2048, 1024, 512, 128, 32))

    print(f"device: {jax.devices()[0].device_kind} ({jax.default_backend()}), jax {jax.__version__}")
    print(f"{'points':>8} {'batch':>6} {'search':>14} {'fwd+bwd ms':>11} {'fwd ms':>8} {'compile s':>10}  "
          f"sites per level (mean)")
    encoder_rows = []
    for method in args.search_methods:
        method_cfg = dataclasses.replace(cfg, kernel_map_search=method)
        for num_points in args.points:
            row = {**bench_encoder(method_cfg, args.batch, num_points, args.repeats),
                   "search_method": kernel_map.search_method(method)}
            encoder_rows.append(row)
            levels = " ".join(f"{int(row['mean_counts'][f'stride{s}'])}/{int(row['mean_counts'][f'capacity{s}'])}"
                              for s in cfg.strides)
            print(f"{num_points:>8} {args.batch:>6} {row['search_method']:>14} {row['fwd_bwd_ms']:>11.2f} "
                  f"{row['fwd_ms']:>8.2f} {row['compile_s']:>10.1f}  {levels}")
    print(f"\n{'op':<40} {'voxels':>8} {'C':>4} {'ms':>9}")
    micro_rows = []
    for num_voxels in args.micro_voxels:
        for row in bench_micro(num_voxels, 64, args.repeats):
            micro_rows.append(row)
            print(f"{row['op']:<40} {row['voxels']:>8} {row['channels']:>4} {row['ms']:>9.3f}")
    write_json_atomic(args.out, {"device": jax.devices()[0].device_kind, "backend": jax.default_backend(),
                                 "jax": jax.__version__, "config": dataclasses.asdict(cfg),
                                 "encoder": encoder_rows, "micro": micro_rows})
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
