"""The filmstrip and the animation options of `gpskit video`."""

import numpy as np
import pytest

from gpskit.video import filmstrip, filmstrip_indices


def _frames(T=50, h=6, w=8):
    """Frames whose pixels all hold their own time index, so a strip shows which ones it took."""
    return np.broadcast_to(np.arange(T, dtype=np.uint8)[:, None, None, None], (T, h, w, 3)).copy()


def test_filmstrip_indices_spread_over_the_rollout():
    assert filmstrip_indices(50, 5).tolist() == [0, 12, 24, 37, 49]
    assert filmstrip_indices(50, 1).tolist() == [0]
    assert filmstrip_indices(3, 3).tolist() == [0, 1, 2]
    with pytest.raises(ValueError, match="the rollout has 3"):
        filmstrip_indices(3, 4)
    with pytest.raises(ValueError, match="at least 1"):
        filmstrip_indices(3, 0)


def test_filmstrip_puts_the_chosen_frames_side_by_side_in_time_order():
    strip = filmstrip(_frames(), 4, gap=2)
    assert strip.shape == (6, 4 * 8 + 3 * 2, 3) and strip.dtype == np.uint8
    starts = [i * (8 + 2) for i in range(4)]
    assert [int(strip[0, s, 0]) for s in starts] == filmstrip_indices(50, 4).tolist()
    for s in starts:  # each panel is one frame, whole
        assert (strip[:, s:s + 8] == strip[0, s, 0]).all()
    for s in starts[:-1]:  # white gaps between the panels
        assert (strip[:, s + 8:s + 10] == 255).all()


@pytest.mark.slow
def test_cli_writes_a_filmstrip_and_a_strided_gif(tmp_path):
    import imageio.v2 as imageio

    from gpskit.cli import main

    d = tmp_path / "run"
    assert main(["--quiet", "train", "basket-in", "--iterations", "1", "--samples", "1", "--out", str(d)]) == 0
    png = tmp_path / "strip.png"
    assert main(["--quiet", "video", str(d), "--filmstrip", "5", "--width", "80", "--height", "60",
                 "--out", str(png)]) == 0
    img = imageio.imread(png)
    assert img.shape[:2] == (60, 5 * 80 + 4 * 4) and img.std() > 1
    assert main(["--quiet", "video", str(d), "--filmstrip", "5", "--out", str(tmp_path / "s.gif")]) == 2

    gif = tmp_path / "v.gif"
    assert main(["--quiet", "video", str(d), "--stride", "3", "--width", "80", "--height", "60",
                 "--out", str(gif)]) == 0
    frames = imageio.mimread(gif)
    assert len(frames) == 17 and frames[0].shape[:2] == (60, 80)  # frames 0, 3, ..., 48 of 50
    assert main(["--quiet", "video", str(d), "--stride", "0", "--out", str(gif)]) == 2


def _project(task, camera, points, width, height):
    """Pixel coordinates (column, row) and depth of world ``points`` seen by a named pinhole
    camera (MuJoCo's: looks along its -z axis, y up, vertical field of view ``cam_fovy``)."""
    import mujoco

    cam = mujoco.mj_name2id(task.model, mujoco.mjtObj.mjOBJ_CAMERA, camera)
    R = task.data.cam_xmat[cam].reshape(3, 3)
    local = (points - task.data.cam_xpos[cam]) @ R  # coordinates along the camera's axes
    depth = -local[:, 2]
    f = 0.5 * height / np.tan(np.deg2rad(task.model.cam_fovy[cam]) / 2)
    return np.stack([width / 2 + f * local[:, 0] / depth, height / 2 - f * local[:, 1] / depth], 1), depth, f


def test_trace_changes_the_frame_only_near_its_projected_path():
    from gpskit.tasks.registry import make_task

    task = make_task("basket-in")
    task.reset(0)
    W, H, radius = 640, 480, 0.015  # the radius Physics.render draws a trace with
    ee = task.end_effector_position()
    # a path in front of the arm's plane (towards the camera), so that no part of it is hidden
    path = ee + np.array([0.0, -0.3, 0.0]) + np.linspace(0, 1, 12)[:, None] * np.array([0.4, 0.0, -0.2])
    plain = task.render(W, H, camera="side").astype(int)
    traced = task.render(W, H, camera="side", trace=path).astype(int)
    assert (task.render(W, H, camera="side").astype(int) == plain).all()  # the trace does not stay in the scene

    changed = np.abs(traced - plain).sum(-1) > 0
    uv, depth, f = _project(task, "side", path, W, H)
    assert (uv[:, 0] > 0).all() and (uv[:, 0] < W).all() and (uv[:, 1] > 0).all() and (uv[:, 1] < H).all()
    rows, cols = np.nonzero(changed)
    pix = np.stack([cols + 0.5, rows + 0.5], 1)
    nearest = np.min(np.linalg.norm(pix[:, None] - uv[None], axis=-1), axis=1)
    r_px = f * radius / depth.min()
    print("DBG", r_px, changed.sum(), nearest.max(), len(path)); assert changed.sum() > 0.5 * len(path) * np.pi * r_px ** 2  # most of each sphere's disc is drawn
    assert nearest.max() < r_px + 2  # and nothing farther than a sphere's radius from the path
    for p in uv:  # every point of the path is drawn
        c, r = int(p[0]), int(p[1])
        assert changed[r - 1:r + 2, c - 1:c + 2].any()


@pytest.mark.filterwarnings("ignore::DeprecationWarning")     # imageio's plugins, probed for an .mp4 writer
def test_a_size_beyond_the_framebuffer_and_mp4_without_ffmpeg_are_one_line_each(tmp_path, capsys):
    import importlib.util

    from gpskit.cli import main

    d = tmp_path / "run"
    assert main(["--quiet", "train", "peg2d", "--iterations", "1", "--samples", "1", "--out", str(d)]) == 0
    capsys.readouterr()
    assert main(["--quiet", "video", str(d), "--width", "5000", "--out", str(tmp_path / "v.gif")]) == 2
    assert capsys.readouterr().err == ("gpskit: error: rendering: Image width 5000 > framebuffer width 1280; choose "
                                       "a smaller width or height\n")
    if importlib.util.find_spec("imageio_ffmpeg") is None:
        assert main(["--quiet", "video", str(d), "--width", "32", "--height", "32", "--out",
                     str(tmp_path / "v.mp4")]) == 2
        assert capsys.readouterr().err == ("gpskit: error: --out: writing .mp4 needs imageio's ffmpeg backend: pip "
                                           "install \"imageio[ffmpeg]\"; .gif works without it\n")
    # A write that fails on the file itself says so, not that a backend is missing.
    import imageio.v2

    def unwritable(path, *a, **kw):
        raise PermissionError(13, "Permission denied", str(path))

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(imageio.v2, "mimsave", unwritable)
        assert main(["--quiet", "video", str(d), "--width", "32", "--height", "32", "--out",
                     str(tmp_path / "v.mp4")]) == 2
    err = capsys.readouterr().err
    assert err.startswith(f"gpskit: error: --out: cannot write {tmp_path / 'v.mp4'}: ") and "Permission denied" in err
