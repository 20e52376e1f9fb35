"""The demos CLI: argument errors, previews of a synthetic dataset, and a tiny end-to-end MJX run."""

import json
import os
import sys

import numpy as np
import pytest

from foarjax import demos
from foarjax.collect import generate, previews
from foarjax.data import field_specs, write_dataset


def synthetic_episode_batch(rng, height=6, width=8, length=12):
    """One stacked episode with a known camera, a tilted depth plane and a force burst at 0.5 s."""
    out = {}
    for name, spec in field_specs(height, width).items():
        lead = {"control": (1, length), "ft": (1, 10 * length), "episode": (1,)}[spec.rate]
        out[name] = np.zeros((*lead, *spec.shape), spec.dtype)
    out["rgb"] = rng.integers(0, 256, out["rgb"].shape).astype(np.uint8)
    rows = np.arange(height)[:, None] * np.ones((1, width))
    out["depth"][:] = (800 + 20 * rows).astype(np.uint16)
    out["depth"][0, :, 0, 0] = 0                      # one missing return per frame
    out["intrinsics"][0] = [[10.0, 0, 3.5], [0, 10.0, 2.5], [0, 0, 1]]
    out["cam_to_world"][0] = np.eye(4)
    out["ft"][0, 50:53, 2] = 15.0
    out["ft_time"][0] = np.arange(10 * length) / 100.0
    out["progress"][0] = np.linspace(0, 1, length)
    out["length"] = np.array([length], np.int32)
    return out


def keyed_rollout(keys, t_max=5):
    """A stand-in for the expert rollout: every field a cheap pure function of its episode's key."""
    import jax
    import jax.numpy as jnp

    def one(key):
        phase = (key[0] ^ key[1]).astype(jnp.float32) * 1e-6
        out = {}
        for i, (name, spec) in enumerate(field_specs(None, None).items()):
            if name == "seed":  # stream_batches adds it
                continue
            lead = {"control": (t_max,), "ft": (10 * t_max,), "episode": ()}[spec.rate]
            shape = (*lead, *spec.shape)
            value = jnp.sin(jnp.arange(int(np.prod(shape)), dtype=jnp.float32).reshape(shape) * 0.37 + i + phase)
            out[name] = (value * 3).astype(spec.dtype) if spec.dtype != "float32" else value
        out["length"] = (1 + key[1] % t_max).astype(jnp.int32)
        out["success"] = out["score"] > 0.0
        out["metric_erased"] = out["score"] * 0.5
        return out

    return jax.vmap(one)(keys)


def test_batches_do_not_change_the_episodes(tmp_path):
    from foarjax.data import DatasetWriter, open_dataset

    from foarjax.sim.rollout import keys_from_seeds

    seeds = generate.episode_seeds(3, 5)
    keys = keys_from_seeds(seeds)
    checksums = []
    for batch in (2, 5):
        with DatasetWriter(tmp_path / f"b{batch}", task="wipe", generator_config={}) as writer:
            run = generate.stream_batches(keyed_rollout, seeds, batch, writer, progress=False)
        assert run["lane_steps"] == (6 if batch == 2 else 5) * 5 and run["success"].shape == (5,)
        checksums.append(open_dataset(tmp_path / f"b{batch}", verify="full").meta["checksums"])
    assert checksums[0] == checksums[1]
    ds = open_dataset(tmp_path / "b2")
    assert run["metrics"]["erased"] == pytest.approx(float(np.mean(ds["metric_erased"])), rel=1e-6)
    np.testing.assert_array_equal(run["success"], ds["success"])
    for i in (0, 4):
        direct = {k: np.asarray(v)[0] for k, v in keyed_rollout(keys[i:i + 1]).items()}
        assert ds.episode(i)["length"] == direct["length"] and ds.episode(i)["seed"] == 3 + i
        np.testing.assert_allclose(ds.episode(i)["ft"], direct["ft"][:10 * direct["length"]], atol=1e-5)


def test_argument_errors(capsys):
    for argv, message in [(["--task", "mop"], "unknown task 'mop'"), (["--num", "0"], "--num must be >= 1"),
                          (["--camera", "64by48"], "--camera expects WxH"),
                          (["--steps-per-call", "0"], "--steps-per-call must be >= 1"),
                          (["--task", "peel", "--disturbance", "move"], "applies to wipe_general only")]:
        with pytest.raises(SystemExit):
            demos.parse_args(argv)
        assert message in capsys.readouterr().err
    args = demos.parse_args(["--task", "chop", "--num", "3", "--camera", "32x24"])
    assert (args.out, args.batch, args.camera) == (os.path.join("data", "chop"), 3, (32, 24))


def test_previews_of_a_synthetic_dataset(tmp_path, o3d):

    episodes = synthetic_episode_batch(np.random.default_rng(0))
    write_dataset(tmp_path / "ds", episodes, task="wipe", generator_config={})
    paths = previews.write_previews(str(tmp_path / "ds"))
    assert paths["cloud_written_by"] == "open3d"
    for key in ("frames", "ft"):
        with open(paths[key], "rb") as f:
            assert f.read(8) == b"\x89PNG\r\n\x1a\n"
    cloud = o3d.io.read_point_cloud(paths["cloud"])
    # Reference back-projection in float64: x = (u - cx) z / fx, y = (v - cy) z / fy, z = depth.
    v, u = np.mgrid[0:6, 0:8]
    z = (800 + 20 * v) / 1000.0
    want = np.stack([(u - 3.5) * z / 10.0, (v - 2.5) * z / 10.0, z], -1).reshape(-1, 3)[1:]
    np.testing.assert_allclose(np.asarray(cloud.points), want, atol=1e-6)
    middle = 6
    np.testing.assert_allclose(np.asarray(cloud.colors) * 255, episodes["rgb"][0, middle].reshape(-1, 3)[1:],
                               atol=1e-3)


def test_ascii_ply_without_open3d(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "open3d", None)  # makes `import open3d` raise ImportError
    points = np.random.default_rng(1).normal(size=(5, 3))
    colours = np.arange(15, dtype=np.uint8).reshape(5, 3)
    writer = previews.write_point_cloud_ply(str(tmp_path / "c.ply"), points, colours)
    assert writer.startswith("ascii")
    lines = (tmp_path / "c.ply").read_text().splitlines()
    body = lines[lines.index("end_header") + 1:]
    assert "element vertex 5" in lines and len(body) == 5
    values = np.array([line.split() for line in body], float)
    np.testing.assert_allclose(values[:, :3], points, atol=1e-5)
    np.testing.assert_array_equal(values[:, 3:], colours)


@pytest.mark.slow  # compiles the wipe rollout as one call and as calls of 2 steps
def test_tiny_end_to_end_run_is_valid_and_bit_identical(tmp_path, capsys, monkeypatch):
    """Run "b" issues the steps as two jitted calls of 2 (--steps-per-call) and must write the same bytes."""
    monkeypatch.setenv("FOARJAX_CACHE_DIR", str(tmp_path / "jax_cache"))  # the second run compiles from it
    from foarjax.data import open_dataset, validate_dataset

    # Batch 2, 4 steps, 16x12: the rollout tests/test_train_loop.py generates its dataset with (compiled once).
    argv = ["--task", "wipe", "--num", "3", "--batch", "2", "--max-steps", "4", "--camera", "16x12",
            "--seed", "5", "--quiet"]
    assert demos.main(argv + ["--out", str(tmp_path / "a")]) == 0
    table = capsys.readouterr().out
    assert "expert ASR" in table and "physics steps/s" in table and "compile (s)" in table
    line = next(l for l in table.splitlines() if l.startswith("time parts (s)"))
    assert line.split()[3] == "setup" and ", preview " in line and ", total " in line
    parts = json.loads((tmp_path / "a" / "demos_summary.json").read_text())["parts_s"]
    assert list(parts) == ["setup", "compile", "rollout", "write", "validate", "preview", "total"]
    # the parts are disjoint spans of the command: together they fit in its total
    assert all(v >= 0 for v in parts.values()) and sum(parts.values()) - parts["total"] <= parts["total"]
    assert demos.main(argv + ["--out", str(tmp_path / "b"), "--no-preview", "--steps-per-call", "2"]) == 0
    meta_a = validate_dataset(tmp_path / "a", expected_task="wipe")
    meta_b = validate_dataset(tmp_path / "b", expected_task="wipe")
    assert meta_a["checksums"] == meta_b["checksums"]
    assert meta_a["num_episodes"] == 3 and meta_a["image_size"] == [12, 16]
    ds = open_dataset(tmp_path / "a")
    assert np.all(ds["length"] <= 4) and ds.episode(2)["rgb"].shape[1:] == (12, 16, 3)
    assert os.path.isfile(tmp_path / "a" / "preview" / "episode0_ft.png")
    assert not os.path.exists(tmp_path / "b" / "preview")


@pytest.mark.parametrize("expert, overrides, noise_mm, put_down, xy_mm, approach_mm", [
    ("true", None, 0.0, "memory", 0.0, 0.0), ("ft", {"grasp_knowledge": "ft"}, 0.0, "memory", 0.0, 0.0),
    ("ft", {"grasp_knowledge": "ft"}, 2.0, "memory", 0.0, 0.0),
    ("ft", {"grasp_knowledge": "ft", "put_down": "feel"}, 0.0, "feel", 0.0, 0.0),
    ("ft", {"grasp_knowledge": "ft"}, 2.0, "memory", 3.0, 0.0),
    ("ft", {"grasp_knowledge": "ft"}, 2.0, "memory", 0.0, 4.0)])
def test_expert_choice_reaches_the_collector_and_the_dataset(tmp_path, monkeypatch, expert, overrides, noise_mm,
                                                             put_down, xy_mm, approach_mm):
    """--expert picks the scripted expert's grasp_knowledge (the default runs it without overrides, so older
    datasets regenerate unchanged) and is written into the dataset's generator config; --contact-noise-mm
    reaches the collector in metres and is recorded only when set; so are --put-down feel, the sideways
    --contact-noise-xy-mm and --approach-noise-xy-mm."""
    from foarjax.data import open_dataset
    from foarjax.sim import rollout

    seen = {}

    def fake_collector(task, *, render, expert_overrides, steps, steps_per_call, contact_noise, contact_noise_xy,
                       approach_noise_xy):
        seen.update(render=render, overrides=expert_overrides, contact_noise=contact_noise, xy=contact_noise_xy,
                    approach=approach_noise_xy)
        return lambda keys: keyed_rollout(keys, t_max=4)

    monkeypatch.setattr(rollout, "make_collector", fake_collector)
    args = demos.parse_args(["--num", "2", "--no-render", "--expert", expert, "--out", str(tmp_path / "d"), "--quiet",
                             "--contact-noise-mm", str(noise_mm), "--put-down", put_down,
                             "--contact-noise-xy-mm", str(xy_mm), "--approach-noise-xy-mm", str(approach_mm)])
    summary = generate.generate_demos(args.request)
    assert seen == {"render": False, "overrides": overrides, "contact_noise": pytest.approx(noise_mm / 1000),
                    "xy": pytest.approx(xy_mm / 1000), "approach": pytest.approx(approach_mm / 1000)}
    assert summary["expert"] == expert
    config = open_dataset(tmp_path / "d").meta["generator_config"]
    assert config["expert"] == expert
    assert config.get("contact_noise") == (pytest.approx(noise_mm / 1000) if noise_mm else None)
    assert config.get("put_down") == (None if put_down == "memory" else put_down)
    assert config.get("contact_noise_xy") == (pytest.approx(xy_mm / 1000) if xy_mm else None)
    assert config.get("approach_noise_xy") == (pytest.approx(approach_mm / 1000) if approach_mm else None)


def test_unknown_expert_is_one_clear_error(capsys):
    with pytest.raises(SystemExit):
        demos.parse_args(["--expert", "oracle"])
    assert "--expert" in capsys.readouterr().err
    with pytest.raises(ValueError, match="--expert must be one of true, nominal, ft"):
        generate.DemoRequest(expert="oracle").checked()
    with pytest.raises(ValueError, match="--put-down feel needs --expert ft on wipe"):
        generate.DemoRequest(expert="true", put_down="feel").checked()
    with pytest.raises(ValueError, match="--put-down feel needs --expert ft on wipe"):
        generate.DemoRequest(task="peel", expert="ft", put_down="feel").checked()


@pytest.mark.parametrize("expert, put_down, items, overrides", [
    ("ft", "memory", ["wipe_end=path"], {"grasp_knowledge": "ft", "wipe_end": "path"}),
    ("ft", "feel", ["wipe_end=path", "rows=4"], {"grasp_knowledge": "ft", "put_down": "feel", "wipe_end": "path",
                                                 "rows": 4}),
    ("true", "memory", ["wipe_end=path"], {"wipe_end": "path"}),
    ("true", "memory", ["wipe_end=ink"], None)])
def test_expert_config_reaches_the_collector_and_the_dataset(tmp_path, monkeypatch, expert, put_down, items,
                                                             overrides):
    """--expert-config FIELD=VALUE changes the expert's config after --expert and --put-down; the collector
    gets only what differs from the default expert (none: the default, unchanged datasets) and the dataset
    records the items as given."""
    from foarjax.data import open_dataset
    from foarjax.sim import rollout

    seen = {}

    def fake_collector(task, *, expert_overrides, **kwargs):
        seen.update(overrides=expert_overrides)
        return lambda keys: keyed_rollout(keys, t_max=4)

    monkeypatch.setattr(rollout, "make_collector", fake_collector)
    argv = ["--num", "2", "--no-render", "--expert", expert, "--put-down", put_down, "--out", str(tmp_path / "d"),
            "--quiet"]
    for item in items:
        argv += ["--expert-config", item]
    generate.generate_demos(demos.parse_args(argv).request)
    assert seen["overrides"] == overrides
    assert open_dataset(tmp_path / "d").meta["generator_config"]["expert_config"] == items


def test_task_config_reaches_the_task_and_the_dataset(tmp_path, monkeypatch):
    """--task-config FIELD=VALUE changes the task's config (parsed as a Python literal) before the collector
    sees the task, and the dataset records the changed config, so training rebuilds the same state."""
    from foarjax.data import open_dataset
    from foarjax.sim import rollout

    seen = {}

    def fake_collector(task, **kwargs):
        seen.update(blocks=task.cfg.progress_blocks, pool=task.cfg.progress_pool, state_dim=task.state_dim)
        return lambda keys: keyed_rollout(keys, t_max=4)

    monkeypatch.setattr(rollout, "make_collector", fake_collector)
    args = demos.parse_args(["--num", "2", "--no-render", "--out", str(tmp_path / "d"), "--quiet",
                             "--task-config", "progress_blocks=(4, 5)", "--task-config", "progress_pool=any"])
    generate.generate_demos(args.request)
    assert seen["blocks"] == (4, 5) and seen["pool"] == "any"
    config = open_dataset(tmp_path / "d").meta["generator_config"]["task_config"]
    assert config["progress_blocks"] == [4, 5] and config["progress_pool"] == "any"
