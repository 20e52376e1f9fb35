"""Chop task: cut-bin progress model, segments and cutting resistance against hand-built cases."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.sim.tasks import chop
from expert_episode import expert_episode_fn, phase_and_progress

CFG = chop.ChopProgressConfig(num_bins=20, pepper_half_length=0.05, pepper_radius=0.015,
                              blade_half_thickness=0.0026, blade_half_length=0.04, board_reach_tol=0.002,
                              cut_force_min=8.0, resistance_force=10.0, resistance_damping=40.0)


def _cut(cut, along, lateral=0.0, height=-0.001, force=12.0):
    return np.asarray(jax.jit(chop.register_cut, static_argnums=5)(
        jnp.asarray(cut), jnp.float32(along), jnp.float32(lateral), jnp.float32(height), jnp.float32(force), CFG))


def _reference_segments(cut):
    lengths, run = [], 0
    for c in cut:
        if c:
            if run:
                lengths.append(run)
            run = 0
        else:
            run += 1
    if run:
        lengths.append(run)
    return np.asarray(lengths, np.float64) / len(cut)


def test_cut_through_onto_the_board_marks_the_bins_under_the_blade():
    # Bin width 5 mm, centres -0.0475 + 0.005 i; blade at 0.0 with half thickness 2.6 mm covers bins 9, 10.
    cut = _cut(np.zeros(20, bool), 0.0)
    np.testing.assert_array_equal(np.flatnonzero(cut), [9, 10])


@pytest.mark.parametrize("height, force, lateral, why", [(0.004, 12.0, 0.0, "stopped above the board"),
                                                         (-0.001, 5.0, 0.0, "pressed too lightly"),
                                                         (-0.001, 12.0, 0.03, "blade does not span the pepper")])
def test_partial_cuts_do_not_register(height, force, lateral, why):
    assert not _cut(np.zeros(20, bool), 0.0, lateral, height, force).any(), why


def test_segments_of_hand_built_cuts():
    cut = np.zeros(20, bool)
    cut[[4, 5, 12]] = True
    count, lengths, mask = jax.jit(chop.segments)(jnp.asarray(cut))
    assert int(count) == 3
    np.testing.assert_array_equal(np.asarray(mask), np.arange(20) < 3)
    np.testing.assert_allclose(np.asarray(lengths)[:3], [4 / 20, 6 / 20, 7 / 20], atol=1e-7)
    assert np.all(np.asarray(lengths)[3:] == 0)
    stats = chop.segment_stats(jnp.asarray(cut))
    np.testing.assert_allclose(float(stats["norm_length_mean"]), np.mean([0.2, 0.3, 0.35]), atol=1e-6)
    np.testing.assert_allclose(float(stats["norm_length_std"]), np.std([0.2, 0.3, 0.35]), atol=1e-6)


def test_uncut_and_end_cuts_make_one_segment():
    count, lengths, _ = chop.segments(jnp.zeros(20, bool))
    assert int(count) == 1 and float(lengths[0]) == pytest.approx(1.0)
    cut = np.zeros(20, bool)
    cut[[0, 19]] = True
    count, lengths, _ = chop.segments(jnp.asarray(cut))
    assert int(count) == 1 and float(lengths[0]) == pytest.approx(18 / 20)
    count, _, mask = chop.segments(jnp.ones(20, bool))
    assert int(count) == 0 and not np.asarray(mask).any()
    assert float(chop.segment_stats(jnp.ones(20, bool))["norm_length_mean"]) == 0.0


def test_random_cuts_match_loop_reference():
    rng = np.random.default_rng(0)
    for _ in range(20):
        cut = rng.random(20) < rng.uniform(0, 0.6)
        ref = _reference_segments(cut)
        count, lengths, _ = chop.segments(jnp.asarray(cut))
        assert int(count) == len(ref)
        np.testing.assert_allclose(np.asarray(lengths)[: len(ref)], ref, atol=1e-6)
        stats = chop.segment_stats(jnp.asarray(cut))
        if len(ref):
            np.testing.assert_allclose(float(stats["norm_length_std"]), ref.std(), atol=1e-6)


def test_cutting_resistance_acts_only_inside_the_pepper():
    f = jax.jit(chop.cutting_resistance, static_argnums=4)
    assert float(f(0.01, 0.05, 0.0, 0.0, CFG)) == pytest.approx(10.0 + 40.0 * 0.05)
    assert float(f(0.01, -0.05, 0.0, 0.0, CFG)) == pytest.approx(10.0)
    for height, along, lateral in [(0.031, 0.0, 0.0), (-0.001, 0.0, 0.0), (0.01, 0.051, 0.0), (0.01, 0.0, 0.05)]:
        assert float(f(height, 0.05, along, lateral, CFG)) == 0.0


# ---- the task and its expert: one short jitted rollout of 3 envs shared by the tests below -----------
# The expert assumes the nominal (middle) grasp. Envs 0 and 1 share a seed whose grasp is close to the
# middle one, so the nominal expert chops correctly; env 2's seed grasps the knife high on the handle, so
# the blade hangs lower than the expert believes and drives into the board: the protective stop fires.

FAST_EXPERT = dict(grasp_knowledge="nominal", slice_speed=(0.05, 0.05), transit_speed=(0.3, 0.3),
                   approach_speed=0.12)
STEPS = 160


def _find_seed(expert, cfg, want_kind, max_height):
    for seed in range(200):
        expert_key = jax.random.split(jax.random.PRNGKey(seed))[1]
        grasp = expert.sample_grasp(jax.random.split(expert_key, 8)[0], cfg)
        if int(grasp["grasp_kind"]) == want_kind and abs(float(grasp["grasp_height"]) - [0.025, 0, -0.025, 0][want_kind]) <= max_height:
            return seed
    raise AssertionError("no seed with the wanted grasp")


@pytest.fixture(scope="module")
def chop_run():
    from foarjax.sim.experts import chop as expert
    from foarjax.sim.tasks.registry import make

    task = make("chop", planned_cuts=2)
    cfg = expert.ExpertConfig(**FAST_EXPERT)
    middle = _find_seed(expert, cfg, 1, 0.001)
    top = _find_seed(expert, cfg, 0, 0.004)

    episode = expert_episode_fn(task, expert, cfg, STEPS, phase_and_progress)
    keys = jnp.stack([jax.random.PRNGKey(middle), jax.random.PRNGKey(middle), jax.random.PRNGKey(top)])
    state, es, (phase, progress) = jax.jit(jax.vmap(episode))(keys)
    return task, state, es, np.asarray(phase), np.asarray(progress)


def test_same_seed_gives_identical_episodes(chop_run):
    _, state, _, phase, _ = chop_run
    for leaf in jax.tree_util.tree_leaves(state):
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))
    np.testing.assert_array_equal(phase[0], phase[1])


def test_expert_reaches_every_phase_and_chops(chop_run):
    _, state, _, phase, progress = chop_run
    assert set(np.unique(phase[0])) == {0, 1, 2, 3}
    assert np.all(np.diff(phase[0]) >= 0) and np.all(np.diff(progress[0]) >= 0)
    m = jax.tree_util.tree_map(lambda x: float(x[0]), state.metrics)
    assert m["num_segments"] == 3 and m["score"] == 1.0 and m["success"] == 1.0
    assert m["asr_grasp"] == 1.0 and m["asr_place"] == 1.0 and m["protective_stop"] == 0.0
    assert 8.0 <= m["max_board_force"] <= 45.0
    # two cuts at -L/3 and +L/3 (+- 4 mm jitter) of 120 bins, 2 bins of kerf each
    assert abs(m["norm_length_mean"] - (1 - 4 / 120) / 3) < 1e-5
    assert m["norm_length_std"] < 0.05
    assert bool(state.task["in_rack"][0]) and not bool(state.info["grasp_active"][0])


def test_pressing_too_hard_trips_the_protective_stop(chop_run):
    task, state, es, phase, _ = chop_run
    m = jax.tree_util.tree_map(lambda x: float(x[2]), state.metrics)
    assert m["protective_stop"] == 1.0 and m["success"] == 0.0 and m["asr_place"] == 0.0
    assert m["max_board_force"] > task.cfg.protective_stop_force
    # the arm holds still where it stopped; the knife is still in the hand
    tcp = np.asarray(state.data.site_xpos[2, task.robot.tcp_site])
    np.testing.assert_allclose(tcp, np.asarray(state.task["stop_target"][2, :3]), atol=2e-3)
    assert bool(state.info["grasp_active"][2])


def test_paint_marks_the_cuts(chop_run):
    task, state, _, _, _ = chop_run
    one = jax.tree_util.tree_map(lambda x: x[0], state)
    p = task.cfg.progress
    cut = np.zeros(p.num_bins, bool)
    cut[[30, 31, 90]] = True
    one = one.replace(task=dict(one.task, cut=jnp.asarray(cut)))
    rot = np.asarray(one.data.xmat[task.pepper_body])
    centre = np.asarray(one.data.xpos[task.pepper_body])
    along = np.asarray(chop.bin_centres(p))
    points = (centre + along[:, None] * rot[:, 0] + p.pepper_radius * rot[:, 2]).astype(np.float32)
    ids = np.full(p.num_bins, task.pepper_geom, np.int32)
    base = np.tile(np.array([[0.8, 0.1, 0.1]], np.float32), (p.num_bins, 1))
    out = np.asarray(task.paint(one, jnp.asarray(points), jnp.asarray(ids), jnp.asarray(base)))
    skin = np.clip(base[0] * np.asarray(one.task["colour_scale"][0]), 0, 1)
    k = task.cfg.cut_mark_bins
    marked = np.zeros(p.num_bins, bool)
    for i in np.flatnonzero(cut):
        marked[max(i - k, 0):i + k + 1] = True
    assert marked.sum() == 2 + 2 * k + 1 + 2 * k
    np.testing.assert_allclose(out[marked], np.tile([0.95, 0.9, 0.75], (marked.sum(), 1)), atol=1e-6)
    np.testing.assert_allclose(out[~marked], np.tile(skin, ((~marked).sum(), 1)), atol=1e-6)


def test_bad_config_is_rejected():
    from foarjax.sim.experts import chop as expert
    from foarjax.sim.tasks.registry import make

    with pytest.raises(ValueError, match="grasp_knowledge"):
        expert.ExpertConfig(grasp_knowledge="vision")
    with pytest.raises(ValueError, match="planned_cuts"):
        make("chop", planned_cuts=0)
