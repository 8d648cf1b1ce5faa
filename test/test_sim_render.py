"""`dcubed render` writes a video of a rollout that a video reader can open; bad action files are refused."""
import cv2
import numpy as np

from dcubed_ros import cli


def test_render_writes_a_readable_mp4(tmp_path):
    out = tmp_path / "fold.mp4"
    assert cli.main(["render", "--steps", "6", "--every", "2", "--out", str(out), "--arch", "cpu",
                     "--particle-factor", "0.25"]) == 0
    cap = cv2.VideoCapture(str(out))
    frames = []
    while True:
        ok, frame = cap.read()
        if not ok:
            break
        frames.append(frame)
    assert len(frames) == 4  # the start and every second of 6 steps
    assert frames[0].shape[0] >= 300 and frames[0].std() > 5  # a real picture, not a blank frame


def test_render_refuses_nan_actions_and_missing_files(tmp_path, capsys):
    bad = np.zeros((5, 22))
    bad[2, 7] = np.nan
    np.save(tmp_path / "bad.npy", bad)
    assert cli.main(["render", "--actions", str(tmp_path / "bad.npy"), "--out", str(tmp_path / "x.mp4"),
                     "--arch", "cpu", "--particle-factor", "0.25"]) == 2
    err = capsys.readouterr().err
    assert "bad.npy" in err and "non-finite action (env 0, step 2, dim 7)" in err
    assert not (tmp_path / "x.mp4").exists()
    assert cli.main(["render", "--actions", str(tmp_path / "nope.npy"), "--arch", "cpu"]) == 2
    assert "does not exist" in capsys.readouterr().err
