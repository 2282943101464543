"""Video reading: RGB round trip, metadata, and every silent OpenCV failure turned into a clear InputError."""

from pathlib import Path

import numpy as np
import pytest

from vidimit.errors import InputError
from vidimit.video import VideoWriter, list_videos, open_video, probe_dataset


def write_video(path: Path, n: int = 24, size_wh=(64, 48), fps: float = 30.0) -> np.ndarray:
    """A moving red square on grey; returns the frames written."""
    w, h = size_wh
    frames = np.full((n, h, w, 3), 90, np.uint8)
    for t in range(n):
        x = 4 + t % (w - 16)
        frames[t, 10:22, x:x + 12] = (230, 20, 20)
    with VideoWriter(path, fps, size_wh) as wr:
        for f in frames:
            wr.write(f)
    return frames


@pytest.mark.parametrize("suffix", [".mp4", ".avi"])
def test_round_trip_rgb_and_metadata(tmp_path, suffix):
    p = tmp_path / f"v{suffix}"
    frames = write_video(p, n=24, size_wh=(64, 48), fps=25.0)
    r = open_video(p)
    assert (r.info.width, r.info.height, r.info.fps) == (64, 48, 25.0)
    assert r.info.n_frames_announced == 24
    got = r.read_all()
    assert got.shape == (24, 48, 64, 3) and got.dtype == np.uint8
    assert r.info.n_frames == 24 and not r.truncated
    # RGB, not BGR: the square is red in the red channel
    sq = got[5, 12:20, 6 + 5:14 + 5]
    assert sq[..., 0].mean() > 180 and sq[..., 2].mean() < 80
    assert np.abs(got.astype(int) - frames).mean() < 6  # lossy but close
    # a second pass streams again
    assert sum(1 for _ in r) == 24


def test_missing_empty_folder_and_not_a_video(tmp_path):
    with pytest.raises(InputError, match="no such file"):
        open_video(tmp_path / "nope.mp4")
    with pytest.raises(InputError, match="folder"):
        open_video(tmp_path)
    (tmp_path / "empty.mp4").write_bytes(b"")
    with pytest.raises(InputError, match="empty file"):
        open_video(tmp_path / "empty.mp4")
    (tmp_path / "text.mp4").write_text("this is not a video\n" * 20)
    with pytest.raises(InputError, match="not a video"):
        open_video(tmp_path / "text.mp4")


def half_of_a_video(tmp_path: Path, suffix: str, n: int) -> Path:
    """The first half of the bytes of an n-frame video: a file cut short, as by an interrupted download."""
    p = tmp_path / f"v{suffix}"
    write_video(p, n=n)
    data = p.read_bytes()
    cut = tmp_path / f"cut{suffix}"
    cut.write_bytes(data[: len(data) // 2])
    return cut


def test_truncated_mp4_loses_its_index(tmp_path):
    with pytest.raises(InputError, match="cut short"):
        open_video(half_of_a_video(tmp_path, ".mp4", 40))


def test_truncated_avi_names_counts_and_allow_partial(tmp_path):
    cut = half_of_a_video(tmp_path, ".avi", 60)
    r = open_video(cut)
    with pytest.raises(InputError, match=r"decoded \d+ of 60 announced frames.*--allow-partial"):
        for _ in r:
            pass
    r = open_video(cut, allow_partial=True)
    n = sum(1 for _ in r)
    assert 0 < n < 60 and r.truncated and r.info.n_frames == n


def test_list_videos_reads_only_videos_directly_inside(tmp_path):
    d = tmp_path / "rec"
    (d / "truth").mkdir(parents=True)
    write_video(d / "b.mp4", n=3)
    write_video(d / "a.avi", n=3)
    write_video(d / "truth" / "hidden.mp4", n=3)  # truth/ is never read
    (d / ".b.mp4.tmp123.mp4").write_bytes(b"x")  # an atomic writer's temporary
    (d / "notes.txt").write_text("hi")
    assert [p.name for p in list_videos([d])] == ["a.avi", "b.mp4"]
    assert [p.name for p in list_videos([d / "b.mp4", d])] == ["b.mp4", "a.avi"]  # no duplicates
    (tmp_path / "none").mkdir()
    with pytest.raises(InputError, match="no video files"):
        list_videos([tmp_path / "none"])
    with pytest.raises(InputError, match="no such file or folder"):
        list_videos([tmp_path / "missing"])
    with pytest.raises(InputError, match="no video given"):
        list_videos([])


def test_dataset_must_share_size_and_fps(tmp_path):
    write_video(tmp_path / "a.mp4", n=3, size_wh=(64, 48), fps=30)
    write_video(tmp_path / "b.mp4", n=3, size_wh=(64, 48), fps=30)
    infos = probe_dataset(list_videos([tmp_path]))
    assert [i.width for i in infos] == [64, 64]
    write_video(tmp_path / "c.mp4", n=3, size_wh=(80, 48), fps=30)
    with pytest.raises(InputError, match=r"c\.mp4: 80x48 at 30 fps differs from .*a\.mp4: 64x48"):
        probe_dataset(list_videos([tmp_path]))
    (tmp_path / "c.mp4").unlink()
    write_video(tmp_path / "d.mp4", n=3, size_wh=(64, 48), fps=15)
    with pytest.raises(InputError, match=r"d\.mp4: 64x48 at 15 fps"):
        probe_dataset(list_videos([tmp_path]))


def test_truncated_webm_is_caught_and_a_whole_one_is_not(tmp_path):
    p = tmp_path / "v.webm"
    write_video(p, n=60)
    assert sum(1 for _ in open_video(p)) == 60  # its estimated count does not call a whole file truncated
    data = p.read_bytes()
    (tmp_path / "cut.webm").write_bytes(data[: len(data) // 2])
    with pytest.raises(InputError, match="truncated video"):
        for _ in open_video(tmp_path / "cut.webm"):
            pass
