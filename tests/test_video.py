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
