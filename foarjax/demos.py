"""``python -m foarjax.demos``: scripted-expert demonstrations on MJX -> a dataset on disk.

    python -m foarjax.demos --task wipe --num 8 --out data/wipe          # CPU-sized default, minutes
    python -m foarjax.demos --task peel --num 1000 --batch 1000          # one GPU

Parses the flags into a ``foarjax.collect.DemoRequest`` and calls ``generate_demos`` (the library call), then
writes the previews of the first episode into ``<out>/preview/`` (``foarjax.collect.previews``).
"""

from __future__ import annotations

import argparse
import os
import sys
import time

from foarjax import _xla_env
from foarjax.collect.generate import EXPERTS, PUT_DOWNS, TASKS, DemoRequest
from foarjax.common.disturbances import DISTURBANCE_CHOICES


def parse_resolution(text: str) -> tuple[int, int]:
    """'64x48' -> (64, 48): a camera resolution WxH in positive integers."""
    try:
        width, height = (int(v) for v in text.lower().split("x"))
    except ValueError:
        width = height = 0
    if width < 1 or height < 1:
        raise ValueError(f"expected WxH with positive integers, e.g. 64x48; got {text!r}")
    return width, height


def parse_args(argv=None) -> argparse.Namespace:
    parser = argparse.ArgumentParser(
        prog="python -m foarjax.demos",
        description="Scripted-expert demonstrations on MJX (vmapped batches) -> a validated dataset on disk, "
                    "with previews of the first episode in <out>/preview/.")
    parser.add_argument("--task", default="wipe", help=f"one of {', '.join(TASKS)} (default wipe)")
    parser.add_argument("--num", type=int, default=8, help="number of episodes (default 8)")
    parser.add_argument("--out", default=None, help="dataset folder (default data/<task>)")
    parser.add_argument("--seed", type=int, default=0, help="episode i uses seed + i (default 0)")
    parser.add_argument("--batch", type=int, default=None,
                        help="episodes per vmapped rollout (default: min(num, 8); GPUs like 1024+)")
    parser.add_argument("--no-render", action="store_true", help="skip RGB-D rendering (no rgb/depth fields)")
    parser.add_argument("--disturbance", default="none", choices=DISTURBANCE_CHOICES,
                        help="robustness disturbance for wipe_general: new ink, board moved, or both (default none)")
    parser.add_argument("--expert", default="true", choices=EXPERTS,
                        help="what the scripted expert knows of the grasp offset: true (it knows it; default), "
                             "nominal (it assumes the nominal grasp, as vision alone would), ft (it finds "
                             "contact with the wrist F/T and regulates the pressing force)")
    parser.add_argument("--contact-noise-mm", type=float, default=0.0, metavar="MM",
                        help="perturb the executed target's height during contact work by this std (mm), recording "
                             "the expert's own actions: with --expert ft the demos show its force corrections "
                             "(default 0: none)")
    parser.add_argument("--contact-noise-xy-mm", type=float, default=0.0, metavar="MM",
                        help="perturb the executed target sideways (world x and y, each) during contact work by "
                             "this std (mm), recording the expert's own actions: the demos show it bringing the "
                             "pad back onto its path (default 0: none)")
    parser.add_argument("--approach-noise-xy-mm", type=float, default=0.0, metavar="MM",
                        help="perturb the executed target sideways (world x and y, each) during approach and grasp by "
                             "this std (mm), recording the expert's own actions: the demos show it bringing the "
                             "gripper back onto its way to the handle (default 0: none)")
    parser.add_argument("--put-down", default="memory", choices=PUT_DOWNS,
                        help="wipe with --expert ft: how the expert puts the eraser down: memory (at the height "
                             "corrected by the grasp error it measured on the board; default) or feel (it lowers "
                             "slowly until the wrist F/T feels the table, as it finds the board)")
    parser.add_argument("--task-config", action="append", default=[], metavar="FIELD=VALUE",
                        help="change a field of the task's config (repeatable; dotted for nested fields), e.g. "
                             "'progress_blocks=(4, 5)' 'progress_pool=any' for wipe's state progress; the dataset "
                             "records it and training and evaluation use it")
    parser.add_argument("--expert-config", action="append", default=[], metavar="FIELD=VALUE",
                        help="change a field of the task expert's config (repeatable), e.g. 'wipe_end=path' for a "
                             "wipe expert that always wipes its whole zigzag; the dataset records it")
    parser.add_argument("--max-steps", type=int, default=None,
                        help="cap the episode length in control steps at 10 Hz (default: the task's)")
    parser.add_argument("--camera", default=None, metavar="WxH", help="camera resolution, e.g. 64x48 (default: the task's, 128x96)")
    parser.add_argument("--overwrite", action="store_true", help="replace an existing dataset at --out")
    parser.add_argument("--no-preview", action="store_true", help="skip the PNG/PLY previews")
    parser.add_argument("--quiet", action="store_true", help="no progress bar")
    parser.add_argument("--steps-per-call", type=int, default=None, metavar="K",
                        help="control steps per jitted call (default: the whole episode in one call; "
                             "docs/performance.md says when chunks are faster)")
    args = parser.parse_args(argv)
    camera = None
    if args.camera is not None:
        try:
            camera = parse_resolution(args.camera)
        except ValueError:
            parser.error(f"--camera expects WxH with positive integers, e.g. 64x48; got {args.camera!r}")
    try:
        args.request = DemoRequest(
            task=args.task, num=args.num, out=args.out, seed=args.seed, batch=args.batch, render=not args.no_render,
            disturbance=args.disturbance, expert=args.expert, max_steps=args.max_steps, camera=camera,
            contact_noise=args.contact_noise_mm / 1000.0,
            contact_noise_xy=args.contact_noise_xy_mm / 1000.0,
            approach_noise_xy=args.approach_noise_xy_mm / 1000.0, put_down=args.put_down,
            task_config=tuple(args.task_config), expert_config=tuple(args.expert_config),
            overwrite=args.overwrite, steps_per_call=args.steps_per_call, progress=not args.quiet).checked()
    except ValueError as err:
        parser.error(str(err))
    args.out, args.batch, args.camera = args.request.out, args.request.batch, camera
    return args


def main(argv=None) -> int:
    args = parse_args(argv)
    _xla_env.add_cpu_xla_flags()
    _xla_env.enable_compilation_cache()
    from foarjax.common.interrupts import Interrupted, exit_code, raise_on_signals

    try:
        with raise_on_signals():
            return _generate_and_report(args)
    except (FileExistsError, ValueError) as err:
        print(f"foarjax.demos: {err}", file=sys.stderr)
        return 2
    except Interrupted as err:
        from foarjax.data.writer import META_FILE

        if os.path.exists(os.path.join(args.out, META_FILE)):  # stopped while writing the previews
            kept = f"the dataset in {args.out} is complete (its previews may be missing)"
        else:
            kept = f"no dataset written to {args.out} (the partial one was removed)"
        print(f"foarjax.demos: {err}: {kept}", file=sys.stderr)
        return exit_code(err.signum)


def _generate_and_report(args) -> int:
    from foarjax.collect.generate import format_summary, generate_demos
    from foarjax.collect.previews import write_previews
    from foarjax.common.atomic_io import write_json_atomic

    start = time.perf_counter()
    summary = generate_demos(args.request)
    if not args.no_preview:
        preview_start = time.perf_counter()
        summary["preview"] = write_previews(args.out)
        summary["parts_s"]["preview"] = time.perf_counter() - preview_start
    summary["parts_s"]["total"] = time.perf_counter() - start
    print(format_summary(summary))
    for name, path in summary.get("preview", {}).items():
        print(f"{'preview ' + name:<15}  {path}")
    write_json_atomic(os.path.join(args.out, "demos_summary.json"), summary)
    return 0


if __name__ == "__main__":
    sys.exit(main())
