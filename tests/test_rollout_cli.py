"""``python -m foarjax.rollout`` end to end on a tiny untrained FoAR run folder made here."""

import json
import os

import numpy as np
import pytest

from foarjax import rollout, sim
from foarjax.data.pipeline import PipelineConfig
from foarjax.policy import policy_preset
from foarjax.sim.camera import CameraConfig
from untrained_run import write_untrained_run


def _make_run(root, task_name="peel"):
    cfg = policy_preset("tiny", "foar")
    task_cfg = sim.make("peel", camera=CameraConfig(width=32, height=24)).cfg
    pipeline = PipelineConfig(image_size=cfg.image_size, ft_history=cfg.ft_history, horizon=cfg.action_horizon)
    return write_untrained_run(root, cfg, pipeline, task_name, task_cfg, step=3)


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    return _make_run(str(tmp_path_factory.mktemp("cli")))


def test_cli_writes_metrics_video_and_plot(run_dir, tmp_path, capsys):
    out = str(tmp_path / "eval")
    # a policy call every 4 steps (not the default 8) and the newest chunk alone (not the ACT weights)
    code = rollout.main(["--ckpt", run_dir, "--episodes", "3", "--batch", "2", "--max-steps", "9", "--videos", "1",
                         "--inference-every", "4", "--ensemble", "new", "--out", out, "--quiet"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "95 % CI" in printed and "episodes/s" in printed
    with open(os.path.join(out, "metrics.json")) as f:
        result = json.load(f)
    assert result["task"] == "peel" and result["policy"] == "foar" and result["train_step"] == 3
    assert result["num_steps"] == 9 and result["inferences_per_episode"] == 3  # steps 0, 4 and 8
    reactive = result["eval_config"]["reactive"]
    assert reactive["inference_every"] == 4 and reactive["ensemble"]["mode"] == "new"
    assert reactive["ensemble"]["k"] == 0.01 and reactive["mode"] == "reactive"  # the rest stays the authors'
    # peel's: the grasp height (None: nothing grasped in 9 steps) and the stroke's seconds (none yet)
    diagnostics = result["per_episode_diagnostics"]
    assert set(diagnostics) == {"grasp_height", "peel_s", "light_s", "slow_s", "gouge_s", "off_line_s"}
    assert diagnostics["grasp_height"] == [None] * 3 and diagnostics["gouge_s"] == [0.0] * 3
    for name in ("score", "asr_grasp", "asr_peel", "success", "ft_fault"):
        values = result["per_episode"][name]
        assert len(values) == 3 and all(np.isfinite(values)), name  # 2 batches, the padded 4th episode dropped
        agg = result["aggregate"][name]
        assert agg["ci_low"] <= agg["mean"] <= agg["ci_high"] and agg["n"] == 3
    assert result["aggregate"]["asr_grasp"]["method"] == "wilson"
    assert result["aggregate"]["score"]["method"] == "bootstrap"
    throughput = result["throughput"]
    assert throughput["batches"] == 2 and throughput["episodes_per_s"] > 0 and throughput["compile_s"] > 0
    video = os.path.join(out, result["files"]["video_0"])
    assert video.endswith((".mp4", ".gif")) and os.path.getsize(video) > 0
    import imageio.v2 as imageio
    assert len(imageio.mimread(video)) == 3  # one frame per inference step
    assert os.path.getsize(os.path.join(out, "episode0.png")) > 0
    assert not [n for n in os.listdir(out) if n.startswith(".")], "no temporary files left behind"


def test_cli_rejects_other_policy_and_unknown_task(run_dir, tmp_path, capsys):
    assert rollout.main(["--ckpt", run_dir, "--policy", "rise", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert "is from policy 'foar', expected 'rise'" in capsys.readouterr().err
    config_path = os.path.join(run_dir, "checkpoints", "ckpt_3", "config.json")
    with open(config_path) as f:
        config = json.load(f)
    config["task"]["name"] = "stir"
    bad = tmp_path / "bad"
    (bad / "checkpoints" / "ckpt_3").mkdir(parents=True)
    for name in os.listdir(os.path.dirname(config_path)):
        src = os.path.join(os.path.dirname(config_path), name)
        with open(src, "rb") as f:
            (bad / "checkpoints" / "ckpt_3" / name).write_bytes(f.read())
    (bad / "checkpoints" / "ckpt_3" / "config.json").write_text(json.dumps(config))
    assert rollout.main(["--ckpt", str(bad), "--quiet"]) == 2
    assert "unknown task 'stir'" in capsys.readouterr().err


def test_cli_rejects_an_ensemble_decay_that_overflows(run_dir, tmp_path, capsys):
    for flag, k in (("--ensemble-k", "nan"), ("--ensemble-k", "-10"), ("--contact-ensemble-k", "-10")):
        assert rollout.main(["--ckpt", run_dir, flag, k, "--out", str(tmp_path / "x"), "--quiet"]) == 2
        err = capsys.readouterr().err
        assert err.startswith("error: EnsembleConfig.k must be a finite number >=") and err.count("\n") == 1
    assert rollout.main(["--ckpt", run_dir, "--epsilon-mm", "-1", "--out", str(tmp_path / "x"), "--quiet"]) == 2
    assert capsys.readouterr().err == "error: ReactiveConfig.epsilon must be >= 0 (m), got -0.001\n"
    assert not (tmp_path / "x").exists()


def test_cli_default_needs_a_latest_run(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    assert rollout.main(["--quiet"]) == 2
    assert "no LATEST file" in capsys.readouterr().err
    for argv, message in [(["--episodes", "0"], "--episodes must be >= 1"),
                          (["--steps-per-call", "0"], "--steps-per-call must be >= 1"),
                          (["--inference-every", "0"], "--inference-every must be >= 1"),
                          (["--ensemble", "median"], "invalid choice: 'median'")]:
        with pytest.raises(SystemExit):
            rollout.parse_args(argv)
        assert message in capsys.readouterr().err
    assert rollout.parse_args(["--steps-per-call", "5"]).steps_per_call == 5
    defaults = rollout.parse_args([])
    assert defaults.inference_every is None and defaults.ensemble is None  # the authors' 8 and "act"
    assert defaults.ensemble_k is None and rollout.parse_args(["--ensemble-k", "0.3"]).ensemble_k == 0.3
    assert defaults.contact_ensemble_k is None and defaults.epsilon_mm is None
    parsed = rollout.parse_args(["--contact-ensemble-k", "1", "--epsilon-mm", "0"])
    assert parsed.contact_ensemble_k == 1.0 and parsed.epsilon_mm == 0.0
