"""Peel task: skin-cell progress model against hand-built cases and a numpy loop reference."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from foarjax.common.geometry import quat_to_matrix as quat_matrix
from foarjax.sim.tasks import peel
from expert_episode import expert_episode_fn, phase_and_progress

CFG = peel.PeelProgressConfig(num_cells=10, cucumber_half_length=0.05, force_min=2.0, force_max=10.0,
                              min_speed=0.01, blade_half_thickness=0.001, max_lateral=0.01)


def _reference_update(peeled, gouged, s0, s1, lateral, force, dt, cfg):
    peeled, gouged = peeled.copy(), gouged.copy()
    width = 2 * cfg.cucumber_half_length / cfg.num_cells
    for i in range(cfg.num_cells):
        centre = -cfg.cucumber_half_length + (i + 0.5) * width
        swept = (min(s0, s1) - cfg.blade_half_thickness <= centre <= max(s0, s1) + cfg.blade_half_thickness
                 and lateral <= cfg.max_lateral)
        if swept and force > cfg.force_max:
            gouged[i] = True
        if swept and abs(s1 - s0) >= cfg.min_speed * dt and cfg.force_min <= force <= cfg.force_max and not gouged[i]:
            peeled[i] = True
    return peeled, gouged


def _run(peeled, gouged, s0, s1, lateral, force, dt=0.1):
    out = jax.jit(peel.peel_skin, static_argnums=(6, 7))(
        jnp.asarray(peeled), jnp.asarray(gouged), jnp.float32(s0), jnp.float32(s1), jnp.float32(lateral),
        jnp.float32(force), dt, CFG)
    return np.asarray(out[0]), np.asarray(out[1])


def test_cell_centres_are_uniform_over_the_length():
    np.testing.assert_allclose(np.asarray(peel.cell_centres(CFG)), -0.045 + 0.01 * np.arange(10), atol=1e-7)


def test_stroke_in_band_peels_exactly_the_swept_cells():
    none = np.zeros(10, bool)
    peeled, gouged = _run(none, none, -0.032, 0.012, 0.0, 5.0)
    # Centres -0.035 .. 0.015: swept interval [-0.033, 0.013] holds centres -0.025 .. 0.005.
    np.testing.assert_array_equal(peeled, np.isin(np.arange(10), [2, 3, 4, 5]))
    assert not gouged.any()
    assert float(peel.peeled_fraction(jnp.asarray(peeled), jnp.asarray(gouged))) == pytest.approx(0.4)


@pytest.mark.parametrize("force, lateral, s1, why", [(1.0, 0.0, 0.012, "too light"), (5.0, 0.02, 0.012, "off the top"),
                                                     (5.0, 0.0, -0.0315, "too slow")])
def test_nothing_peels_outside_the_conditions(force, lateral, s1, why):
    none = np.zeros(10, bool)
    peeled, gouged = _run(none, none, -0.032, s1, lateral, force)
    assert not peeled.any(), why
    assert not gouged.any(), why


def test_too_much_force_gouges_and_gouged_cells_never_count():
    none = np.zeros(10, bool)
    peeled, gouged = _run(none, none, -0.032, 0.012, 0.0, 20.0)
    np.testing.assert_array_equal(gouged, np.isin(np.arange(10), [2, 3, 4, 5]))
    assert not peeled.any()
    peeled, gouged = _run(peeled, gouged, -0.045, 0.045, 0.0, 5.0)
    np.testing.assert_array_equal(peeled, ~gouged)
    assert float(peel.peeled_fraction(jnp.asarray(peeled), jnp.asarray(gouged))) == pytest.approx(0.6)


def test_random_updates_match_loop_reference():
    rng = np.random.default_rng(0)
    peeled, gouged = np.zeros(10, bool), np.zeros(10, bool)
    ref_p, ref_g = peeled.copy(), gouged.copy()
    for _ in range(30):
        s0, s1 = rng.uniform(-0.06, 0.06, 2)
        lateral, force = rng.uniform(0, 0.015), rng.uniform(0, 14)
        peeled, gouged = _run(peeled, gouged, s0, s1, lateral, force)
        ref_p, ref_g = _reference_update(ref_p, ref_g, np.float32(s0), np.float32(s1), np.float32(lateral),
                                         np.float32(force), 0.1, CFG)
        np.testing.assert_array_equal(peeled, ref_p)
        np.testing.assert_array_equal(gouged, ref_g)


@pytest.mark.parametrize("s0, s1, lateral, force, part", [
    (0.004, 0.005, 0.0, 5.0, "peel"), (0.004, 0.005, 0.0, 1.0, "light"), (0.004, 0.00405, 0.0, 5.0, "slow"),
    (0.004, 0.005, 0.0, 12.0, "gouge"), (0.005, 0.005, 0.0, 12.0, "gouge"), (0.004, 0.005, 0.02, 12.0, "off_line"),
    (0.004, 0.005, 0.02, 5.0, "off_line"), (0.004, 0.005, 0.0, 0.05, None), (0.06, 0.061, 0.0, 5.0, None)])
def test_stroke_part_classifies_one_update(s0, s1, lateral, force, part):
    """Off the top line first, then too hard, too light, too slow, else peeling; nothing while the blade does not
    press the skin or its centre is past the strip's end (CFG: half length 0.05, band 2-10 N, 1 cm/s)."""
    got = np.asarray(peel.stroke_part(jnp.float32(s0), jnp.float32(s1), jnp.float32(lateral), jnp.float32(force),
                                      0.01, CFG))
    want = np.zeros(len(peel.STROKE_PARTS), np.float32)
    if part is not None:
        want[peel.STROKE_PARTS.index(part)] = 1.0
    np.testing.assert_array_equal(got, want)
    # where it peels, peel_skin peels the swept cells (and nowhere else does it peel)
    peeled, _ = peel.peel_skin(jnp.zeros(CFG.num_cells, bool), jnp.zeros(CFG.num_cells, bool), jnp.float32(s0),
                               jnp.float32(s1), jnp.float32(lateral), jnp.float32(force), 0.01, CFG)
    assert bool(np.any(peeled)) == (part == "peel")


def test_axial_coordinates_match_numpy():
    rng = np.random.default_rng(1)
    point, origin = rng.normal(size=(5, 3)), rng.normal(size=3)
    axis = rng.normal(size=3)
    axis /= np.linalg.norm(axis)
    along, across = peel.axial_coordinates(jnp.asarray(point, jnp.float32), jnp.asarray(origin, jnp.float32),
                                           jnp.asarray(axis, jnp.float32))
    rel = point - origin
    np.testing.assert_allclose(np.asarray(along), rel @ axis, atol=1e-5)
    np.testing.assert_allclose(np.asarray(across), np.linalg.norm(np.cross(rel, axis), axis=1), atol=1e-5)


# ---- the task and its expert (one short jitted rollout of 2 envs shared by the tests below) ----------

FAST_EXPERT = dict(peel_speed=(0.06, 0.06), transit_speed=(0.3, 0.3), approach_speed=0.12,
                   stroke_margin=(0.03, 0.03))
STEPS = 130


def _rollout_fn(task, expert, cfg):
    return jax.jit(jax.vmap(expert_episode_fn(task, expert, cfg, STEPS, phase_and_progress)))


@pytest.fixture(scope="module")
def peel_run():
    from foarjax.sim.experts import peel as expert
    from foarjax.sim.tasks.registry import make

    task = make("peel")
    cfg = expert.ExpertConfig(**FAST_EXPERT)
    key = jax.random.PRNGKey(3)
    keys = jnp.stack([key, key])
    state, es, (phase, progress) = _rollout_fn(task, expert, cfg)(keys)
    return task, state, es, np.asarray(phase), np.asarray(progress)


def test_same_seed_gives_identical_episodes(peel_run):
    _, state, _, phase, progress = peel_run
    for leaf in jax.tree_util.tree_leaves(state):
        np.testing.assert_array_equal(np.asarray(leaf[0]), np.asarray(leaf[1]))
    np.testing.assert_array_equal(phase[0], phase[1])


def test_expert_reaches_every_phase_and_succeeds(peel_run):
    _, state, _, phase, progress = peel_run
    assert set(np.unique(phase[0])) == {0, 1, 2, 3}
    assert np.all(np.diff(phase[0]) >= 0), "phases run in order"
    assert np.all(np.diff(progress[0]) >= 0), "peeled skin never grows back"
    metrics = jax.tree_util.tree_map(lambda x: float(x[0]), state.metrics)
    assert metrics["asr_grasp"] == 1.0 and metrics["placed"] == 1.0 and metrics["success"] == 1.0
    assert metrics["peeled_fraction"] >= 0.5 and metrics["gouged_fraction"] == 0.0
    assert 2.0 <= metrics["max_blade_force"] <= 18.0
    # the peeler is back in its rack, the arm let go
    assert bool(state.task["in_rack"][0]) and not bool(state.info["grasp_active"][0])


def test_episode_diagnostics_of_the_expert(peel_run):
    """The expert's clean stroke: time peeling, none gouging; its grasp height is one of the three heights."""
    task, state, _, _, _ = peel_run
    diag = jax.device_get(jax.vmap(task.episode_diagnostics)(state))
    assert set(diag) == {"grasp_height", *(f"{p}_s" for p in peel.STROKE_PARTS)}
    assert diag["peel_s"][0] > 0.5 and diag["gouge_s"][0] == 0.0
    total = sum(float(diag[f"{p}_s"][0]) for p in peel.STROKE_PARTS)
    assert total <= STEPS * 0.1 + 1e-6
    # TCP above the blade's bottom: top 0.114, middle 0.089, bottom 0.064 (the grasp heights' 4 mm jitter)
    height = float(diag["grasp_height"][0])
    assert min(abs(height - h) for h in (0.114, 0.089, 0.064)) < 0.006, height
    # the expert's own knowledge of the grasp agrees: the blade's bottom in the gripper frame from the weld
    bottom = np.asarray(state.info["grasp_pos"][0]) + np.asarray(quat_matrix(state.info["grasp_quat"][0])) @ \
        np.asarray(peel.blade_bottom_in_tool(task.cfg))
    np.testing.assert_allclose(height, -task.robot_cfg.tcp_depth - bottom[2], atol=1e-6)


def test_paint_shows_peeled_and_gouged_cells(peel_run):
    task, state, _, _, _ = peel_run
    one = jax.tree_util.tree_map(lambda x: x[0], state)
    n = task.cfg.progress.num_cells
    peeled = np.zeros(n, bool)
    peeled[:10] = True
    gouged = np.zeros(n, bool)
    gouged[20:25] = True
    one = one.replace(task=dict(one.task, peeled=jnp.asarray(peeled), gouged=jnp.asarray(gouged)))
    rot = np.asarray(one.data.xmat[task.cucumber_body])
    centre = np.asarray(one.data.xpos[task.cucumber_body])
    along = np.asarray(peel.cell_centres(task.cfg.progress))
    top = centre + along[:, None] * rot[:, 0] + task.cfg.cucumber_radius * rot[:, 2]
    side = centre + along[:, None] * rot[:, 0] - task.cfg.cucumber_radius * rot[:, 1]
    points = np.concatenate([top, side]).astype(np.float32)
    ids = np.full(2 * n, task.cucumber_geom, np.int32)
    base = np.tile(np.array([[0.2, 0.5, 0.1]], np.float32), (2 * n, 1))
    out = np.asarray(task.paint(one, jnp.asarray(points), jnp.asarray(ids), jnp.asarray(base)))
    skin = np.clip(base[0] * np.asarray(one.task["colour_scale"][0]), 0, 1)
    np.testing.assert_allclose(out[:10], np.tile([0.78, 0.86, 0.55], (10, 1)), atol=1e-6)
    np.testing.assert_allclose(out[20:25], np.tile([0.55, 0.45, 0.25], (5, 1)), atol=1e-6)
    np.testing.assert_allclose(out[10:20], np.tile(skin, (10, 1)), atol=1e-6)
    np.testing.assert_allclose(out[n:], np.tile(skin, (n, 1)), atol=1e-6)  # the sides are never peeled


def test_bad_names_are_rejected():
    from foarjax.sim.experts import peel as expert
    from foarjax.sim.tasks.registry import make

    with pytest.raises(ValueError, match="grasp_knowledge"):
        expert.ExpertConfig(grasp_knowledge="psychic")
    with pytest.raises(ValueError, match="cucumber_radus"):
        make("peel", cucumber_radus=0.03)
