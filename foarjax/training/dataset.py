"""The dataset a run trains on: generated first if absent, validated, checked against the policy; its
normalization statistics and the run's ``config.json`` content."""

from __future__ import annotations

import hashlib
import json
import os

import numpy as np

from foarjax.common.config import to_dict
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import PolicyConfig
from foarjax.runs import artifacts
from foarjax.training.configs import RunConfig, RunConfigs

DATA_ROOT = "data"
DEFAULT_NUM_DEMOS = 8  # episodes generated when the default dataset folder is empty


def prepare_dataset(run_cfg: RunConfig, *, progress: bool = True, log=print, render: bool = True) -> str:
    """The validated dataset folder for ``run_cfg``, generating ``num_demos`` episodes first if absent
    (without RGB-D when ``render`` is False: enough for state observations, and much faster)."""
    from foarjax.collect import DemoRequest, generate_demos
    from foarjax.data import validate_dataset
    from foarjax.data.writer import META_FILE

    path = run_cfg.data_dir or os.path.join(DATA_ROOT, run_cfg.task)
    if not os.path.exists(os.path.join(path, META_FILE)):
        if os.path.exists(path) and not (os.path.isdir(path) and not os.listdir(path)):
            raise ValueError(f"{path} exists but holds no dataset ({META_FILE} missing); pass another --data or "
                             "remove it")
        if run_cfg.data_dir is not None and run_cfg.num_demos is None:  # a mistyped --data must not start minutes of work
            raise ValueError(f"no dataset at {path}; make one with python -m foarjax.demos --task {run_cfg.task} "
                             f"--out {path}, or pass --num-demos N to generate N episodes there first")
        if os.path.isdir(path):  # an empty folder: the new dataset is moved into its place
            os.rmdir(path)
        num_demos = run_cfg.num_demos or DEFAULT_NUM_DEMOS
        log(f"no dataset at {path}: generating {num_demos} {run_cfg.task} demonstrations first")
        summary = generate_demos(DemoRequest(
            task=run_cfg.task, num=num_demos, out=path, seed=run_cfg.seed, render=render,
            camera=None if run_cfg.demo_camera is None else tuple(run_cfg.demo_camera),
            max_steps=run_cfg.demo_max_steps, progress=progress))
        log(f"generated {summary['episodes']} episodes ({summary['steps']} steps, expert ASR "
            f"{summary['expert_asr']:.2f}) in {summary['compile_s'] + summary['run_s']:.0f} s")
    validate_dataset(path, expected_task=run_cfg.task)
    return path


def dataset_checksum(meta: dict) -> str:
    """SHA-256 over the dataset's per-file checksums (identifies the exact data a run saw)."""
    return hashlib.sha256(json.dumps(meta["checksums"], sort_keys=True).encode()).hexdigest()


def norm_stats_for(dataset, pipeline: PipelineConfig, policy_cfg: PolicyConfig | None = None) -> dict:
    """Action bounds from the demonstrations, widened by the augmentation's reach (see data/normalize); the
    F/T is divided by the policy's ``ft_force_scale`` / ``ft_torque_scale`` (default 80 N, 10 N·m)."""
    from foarjax.data.normalize import NormConfig, compute_norm_stats, compute_state_stats

    policy_cfg = PolicyConfig() if policy_cfg is None else policy_cfg
    action = np.asarray(dataset["action"])
    aug = pipeline.augment
    stats = compute_norm_stats(action[:, :3], width=action[:, 9],
                               translation=aug.translation if aug.spatial else 0.0,
                               rotation_deg=aug.rotation_deg if aug.spatial else 0.0,
                               cfg=NormConfig(force_max=policy_cfg.ft_force_scale,
                                              torque_max=policy_cfg.ft_torque_scale))
    if pipeline.obs == "state":
        stats.update(compute_state_stats(np.asarray(dataset["state"])))
    return stats


def check_dataset_matches(dataset, dataset_path: str, policy_cfg: PolicyConfig) -> None:
    """Raise ValueError if a state-observation policy's dataset has no state, or one of another size."""
    if policy_cfg.obs != "state":
        return
    if "state" not in dataset.fields:
        raise ValueError(f"{dataset_path} has no 'state' field (it was generated before state observations were "
                         f"recorded); regenerate it: python -m foarjax.demos --task {dataset.task} --out DIR --no-render")
    size = dataset.meta["features"]["state"]["shape"][0]
    if size != policy_cfg.state_dim:
        raise ValueError(f"{dataset_path}: its state observations have {size} entries, the policy expects "
                         f"{policy_cfg.state_dim} (the task's state changed since the dataset was made); regenerate it")


def run_config_dict(cfgs: RunConfigs, *, norm_stats: dict, dataset, dataset_path: str) -> dict:
    """The JSON of ``config.json`` (layout in ``foarjax.runs.artifacts``)."""
    generator = dataset.meta.get("generator_config") or {}
    return {
        "format_version": artifacts.RUN_FORMAT_VERSION,
        "run": to_dict(cfgs.run), "policy": to_dict(cfgs.policy), "train": to_dict(cfgs.train),
        "pipeline": to_dict(cfgs.pipeline), "norm_stats": norm_stats,
        "task": {"name": cfgs.run.task, "config": generator.get("task_config")},
        "dataset": {"path": os.path.abspath(dataset_path), "checksum": dataset_checksum(dataset.meta),
                    "num_episodes": dataset.num_episodes, "num_steps": dataset.num_steps},
    }
