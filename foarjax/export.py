"""``python -m foarjax.export``: a trained policy's inference weights as a small run folder of their own.

    python -m foarjax.export --ckpt runs/wipe-foar --out policies/wipe-foar
    python -m foarjax.rollout --ckpt policies/wipe-foar --episodes 200

A training checkpoint holds the parameters, their EMA and AdamW's two moments: four copies of the weights.
The export holds the one copy evaluation uses (the EMA where the run kept one, else the parameters) and
the BatchNorm statistics, float32 and unchanged, with the run's config (policy, pipeline, normalization
statistics, task), so ``rollout`` and ``openloop`` take it like the run itself and give the same
numbers. config.json's ``export`` section names the source checkpoint. An export cannot be resumed:
it has no optimizer state.

``--weights-dtype float16`` stores the weights rounded to float16 (half the bytes; the BatchNorm statistics
stay float32); loading casts them back to float32, so the policy computes as before on weights that differ
from the trained ones by the rounding (relative error <= 2^-11 above 6e-5; docs/usage.md). Evaluate such an
export itself: its scores can differ from the float32 weights' by single episodes.
"""

from __future__ import annotations

import argparse
import os
import sys

EXPORT_SECTION = "export"
WEIGHTS_DTYPES = ("float32", "float16")


def export_policy(source: str, out_dir: str, *, weights_dtype: str = "float32") -> dict:
    """Write the inference weights of ``source`` (a run folder or ``ckpt_<step>`` folder) to ``out_dir``
    as a run folder with one checkpoint, the floating weights stored as ``weights_dtype``; returns
    {"path", "step", "weights", "weights_dtype", "bytes", "source_bytes"}."""
    import jax
    import jax.numpy as jnp

    from foarjax.runs import artifacts
    from foarjax.common.atomic_io import folder_bytes
    from foarjax.runs.checkpoint import save_checkpoint

    if weights_dtype not in WEIGHTS_DTYPES:
        raise ValueError(f"unknown weights dtype {weights_dtype!r}; known: {list(WEIGHTS_DTYPES)}")
    if os.path.exists(os.path.join(out_dir, artifacts.CONFIG_FILE)):
        raise ValueError(f"{out_dir} already holds a run or an export; choose another --out")
    trained = artifacts.load_trained_policy(source)
    section = {"source": os.path.abspath(trained.checkpoint), "step": int(trained.step), "weights": trained.weights}
    params = trained.params
    if weights_dtype != "float32":
        section["weights_dtype"] = weights_dtype
        params = jax.tree_util.tree_map(
            lambda a: a.astype(weights_dtype) if jnp.issubdtype(a.dtype, jnp.floating) else a, params)
    config = dict(trained.config, **{EXPORT_SECTION: section})
    path = save_checkpoint(artifacts.run_paths(out_dir).checkpoints, params=params,
                           state=trained.model_state, opt_state={}, step=trained.step,
                           rng=jax.random.PRNGKey(0), config=config, keep=1)
    artifacts.write_run_config(out_dir, config)
    return {"path": path, "step": int(trained.step), "weights": trained.weights, "weights_dtype": weights_dtype,
            "bytes": folder_bytes(path),
            "source_bytes": folder_bytes(trained.checkpoint)}


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m foarjax.export", description=__doc__.split("\n")[0].strip("`: "))
    parser.add_argument("--ckpt", default=None, help="run folder or ckpt_<step> folder (default: runs/LATEST)")
    parser.add_argument("--out", required=True, help="folder for the export (must not hold a run)")
    parser.add_argument("--weights-dtype", default="float32", choices=WEIGHTS_DTYPES,
                        help="how the weights are stored: float32 (unchanged, default) or float16 (half the bytes, "
                             "cast back to float32 on loading)")
    args = parser.parse_args(argv)
    from foarjax import _xla_env
    from foarjax.runs import artifacts as run_artifacts

    _xla_env.add_cpu_xla_flags()
    try:
        report = export_policy(args.ckpt or run_artifacts.latest_run(), args.out, weights_dtype=args.weights_dtype)
    except ValueError as err:
        print(f"foarjax.export: {err}", file=sys.stderr)
        return 2
    print(f"exported step {report['step']} ({report['weights']} weights, {report['weights_dtype']}) to {report['path']}: "
          f"{report['bytes'] / 2**20:.1f} MB (its source checkpoint: {report['source_bytes'] / 2**20:.1f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
