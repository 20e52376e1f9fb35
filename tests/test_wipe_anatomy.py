"""experiments/wipe_anatomy.py: board frame, where stops trip, row shares, the demos' tracks, bad input."""

import importlib.util
import os

import numpy as np
import pytest

from foarjax.common.geometry import matrix_to_rotation_6d, rotation_6d_to_matrix

REPO = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
_spec = importlib.util.spec_from_file_location("wipe_anatomy", os.path.join(REPO, "experiments", "wipe_anatomy.py"))
anatomy = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(anatomy)


def _rot_z(angle):
    c, s = np.cos(angle), np.sin(angle)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def test_board_frame_inverts_the_board_pose():
    rng = np.random.default_rng(3)
    rot = _rot_z(rng.uniform(-0.4, 0.4)) @ np.linalg.qr(np.eye(3) + 0.05 * rng.normal(size=(3, 3)))[0]
    rot *= np.sign(np.linalg.det(rot))
    centre, local = rng.normal(size=3), rng.normal(size=(5, 3))
    world = local @ rot.T + centre
    # through the state's 6-D rotation, as the script reads the board
    rot_back = np.asarray(rotation_6d_to_matrix(matrix_to_rotation_6d(rot)))
    np.testing.assert_allclose(anatomy.board_frame(world, centre, rot_back), local, atol=1e-5)


def test_stop_places_and_steps():
    steps = 6
    stop = np.zeros((4, steps))
    stop[1, 2:] = stop[2, 3:] = stop[3, 4:] = 1          # episode 0 never stops
    lifted = np.array([True, False, True, True])
    on_board = np.zeros((4, steps), bool)
    on_board[2, 3] = True                                 # at its stop step
    on_board[3, :4] = True                                # over the board before, off it when it stops
    place, step = anatomy.stop_places(stop, lifted, on_board)
    assert [anatomy.STOP_PLACES[p] for p in place] == ["no_stop", "before_grasp", "on_board", "put_down"]
    assert step.tolist() == [-1, 2, 3, 4]


def test_row_shares_bin_half_way_between_rows():
    spacing = 0.05
    y = np.array([[-0.05, -0.026, -0.024, 0.0, 0.024, 0.026, 0.05, 0.2],
                  [0.05] * 8, [0.0] * 8])
    contact = np.ones_like(y, bool)
    contact[0, -1] = False                                # not a contact step: left out
    contact[2] = False                                    # no contact at all
    shares = anatomy.row_shares(y, contact, rows=3, spacing=spacing)
    np.testing.assert_allclose(shares[0], [2 / 7, 3 / 7, 2 / 7])
    np.testing.assert_allclose(shares[1], [0.0, 0.0, 1.0])
    assert np.all(np.isnan(shares[2]))
    x = np.array([[0.01, 0.02, 0.5]])
    low, high = anatomy.contact_extent(x, np.array([[True, True, False]]), 0, 100)
    assert (low, high) == pytest.approx((10.0, 20.0))


def test_demo_tracks_tare_pad_and_pick_each_steps_newest_sample():
    layout = (("tcp_pos", 3), ("object_pos", 3), ("object_rot6d", 6))
    rot = _rot_z(0.3)
    six = np.asarray(matrix_to_rotation_6d(rot))
    lengths, per_step = (3, 2), 4
    states, ft = [], []
    for length in lengths:
        for t in range(length):
            tcp = np.array([0.5, 0.1, 0.2]) + rot @ np.array([0.01 * t, 0.0, 0.0])
            states.append(np.concatenate([tcp, [0.5, 0.1, 0.0], six]))
            for k in range(per_step):
                ft.append([1.0, 2.0, 3.0 + (t * 10.0 + k if k == per_step - 1 else 0.0)])
    dataset = {"state": np.array(states, np.float32), "episode_ends": np.cumsum(lengths),
               "ft": np.array(ft, np.float32), "ft_episode_ends": np.cumsum(lengths) * per_step}
    xyz, force = anatomy.demo_tracks(dataset, layout, rotation_6d_to_matrix)
    assert xyz.shape == (2, 3, 3) and force.shape == (2, 3)
    np.testing.assert_allclose(xyz[0, :, 0], [0.0, 0.01, 0.02], atol=1e-6)
    np.testing.assert_allclose(xyz[0, :, 2], 0.2, atol=1e-6)
    assert np.all(np.isnan(xyz[1, 2]))                   # the shorter episode is padded
    # newest sample of each step (k = 3) less the episode's first sample: 3, 13, 23 N on z
    np.testing.assert_allclose(force[0], [3.0, 13.0, 23.0], atol=1e-5)
    np.testing.assert_allclose(force[1, :2], [3.0, 13.0], atol=1e-5)


def test_demo_widths_pad_each_episode_with_its_last_step():
    layout = (("tcp_pos", 3), ("object_pos", 3))
    state = np.zeros((5, 6), np.float32)
    state[:, 2] = [0.1, 0.2, 0.3, 0.4, 0.5]
    action = np.zeros((5, 10), np.float32)
    action[:, 9] = [0.08, 0.0, 0.08, 0.08, 0.0]
    width, z = anatomy.demo_widths({"state": state, "action": action, "episode_ends": np.array([2, 5])}, layout)
    np.testing.assert_allclose(width, [[0.08, 0.0, 0.0], [0.08, 0.08, 0.0]])
    np.testing.assert_allclose(z, [[0.1, 0.2, 0.2], [0.3, 0.4, 0.5]], atol=1e-7)


def test_missing_checkpoint_is_one_clear_line(tmp_path, capsys):
    code = anatomy.main(["--ckpt", str(tmp_path / "nothing"), "--episodes", "2", "--out", str(tmp_path / "a.json")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and err[0].startswith("error:") and "nothing" in err[0]


def test_close_moments_find_the_first_close_and_the_descent_after_it():
    # episode 0 closes at step 2 while still coming down 3 mm a step; episode 1 closes at rest; 2 never closes
    width = np.array([[0.08, 0.08, 0.0, 0.0, 0.0, 0.0], [0.08, 0.08, 0.08, 0.08, 0.0, 0.0], [0.08] * 6])
    tcp_z = np.array([[0.100, 0.097, 0.094, 0.091, 0.088, 0.090], [0.07] * 6, [0.2] * 6])
    target_z = tcp_z - 0.01
    got = anatomy.close_moments(width, tcp_z, target_z, handle_width=0.03, window=2)
    np.testing.assert_array_equal(got["step"], [2, 4, -1])
    np.testing.assert_allclose(got["tcp_z"][:2], [0.094, 0.07])
    np.testing.assert_allclose(got["target_z"][:2], [0.084, 0.06])
    np.testing.assert_allclose(got["descent"][:2], [0.006, 0.0], atol=1e-12)  # steps 2..4: 0.094 -> 0.088
    assert np.isnan(got["tcp_z"][2]) and np.isnan(got["descent"][2])
    summary = anatomy.close_summary(got, np.array([True, True, True]))
    assert summary["episodes"] == 2 and summary["tcp_mm"] == pytest.approx(82.0)
    assert summary["descent_mm"] == pytest.approx(3.0)
    # without targets (the demonstrations) the target is NaN and its median None
    assert anatomy.close_summary(anatomy.close_moments(width, tcp_z, None, 0.03), np.ones(3, bool))[
        "target_mm"] is None


@pytest.mark.parametrize("finger_yaw_deg, want_deg", [(40.0, 10.0), (220.0, 10.0), (30.0 - 80.0, 80.0)])
def test_reach_at_close_in_the_tool_frame(finger_yaw_deg, want_deg):
    tool_rot = _rot_z(np.radians(30.0))[None]
    tool_pos = np.array([[0.5, 0.1, 0.0]])
    tcp = tool_pos[0] + tool_rot[0] @ np.array([0.01, -0.005, 0.07])
    tcp_pos = np.stack([np.zeros(3), tcp])[None]                   # (1, 2, 3): the close at step 1
    # the TCP frame points down (rotation by pi about x), turned about world z so its y axis is the fingers'
    down = np.diag([1.0, -1.0, -1.0])
    tcp_rot = np.stack([np.eye(3), _rot_z(np.radians(finger_yaw_deg - 90.0)) @ _rot_z(np.radians(90.0)) @ down])[None]
    got = anatomy.reach_at_close(np.array([1]), tcp_pos, tcp_rot, tool_pos, tool_rot)
    np.testing.assert_allclose([got["along"][0], got["across"][0]], [0.01, -0.005], atol=1e-12)
    np.testing.assert_allclose(got["yaw_error"][0], want_deg, atol=1e-6)
    none = anatomy.reach_at_close(np.array([-1]), tcp_pos, tcp_rot, tool_pos, tool_rot)
    assert np.isnan(none["along"][0]) and np.isnan(none["yaw_error"][0])
