import json
import os
import stat

import pytest

from foarjax.common.atomic_io import save_figure_atomic, write_json_atomic, write_text_atomic


def test_text_and_json_are_complete_and_readable(tmp_path):
    path = tmp_path / "sub" / "a.json"
    write_json_atomic(str(path), {"x": [1, 2]})
    assert json.loads(path.read_text()) == {"x": [1, 2]}
    assert stat.S_IMODE(os.stat(path).st_mode) & 0o044  # not the 0600 of a bare temp file
    write_text_atomic(str(path), "second")
    assert path.read_text() == "second"
    assert sorted(os.listdir(path.parent)) == ["a.json"]  # no temporary left behind


def test_failed_write_leaves_old_file_and_no_temp(tmp_path):
    path = tmp_path / "b.json"
    write_text_atomic(str(path), "old")
    with pytest.raises(TypeError):
        write_json_atomic(str(path), {"bad": object()})
    assert path.read_text() == "old"
    assert os.listdir(tmp_path) == ["b.json"]


def test_figure(tmp_path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots()
    ax.plot([0, 1], [1, 0])
    out = save_figure_atomic(fig, str(tmp_path / "p.png"))
    assert open(out, "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    assert os.listdir(tmp_path) == ["p.png"]


def test_atomic_target_publishes_on_success_only(tmp_path):
    from foarjax.common.atomic_io import atomic_target

    path = tmp_path / "clip.ply"
    with atomic_target(str(path)) as tmp:
        assert tmp.endswith(".ply") and os.path.dirname(tmp) == str(tmp_path)  # the writer sees the extension
        with open(tmp, "w") as f:
            f.write("ply\n")
    assert path.read_text() == "ply\n"
    assert stat.S_IMODE(os.stat(path).st_mode) & 0o044
    with pytest.raises(RuntimeError):
        with atomic_target(str(path)) as tmp:
            with open(tmp, "w") as f:
                f.write("half")
            raise RuntimeError("writer failed")
    assert path.read_text() == "ply\n" and os.listdir(tmp_path) == ["clip.ply"]
