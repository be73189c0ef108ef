import shutil
import struct
import time

import cv2
import pytest
import numpy as np

from edge_agent.avi import MjpegAviWriter
from edge_agent.video import VideoSink


def frames(n, w=160, h=120):
    out = []
    for i in range(n):
        img = np.zeros((h, w, 3), np.uint8)
        cv2.circle(img, (10 + 4 * i, 60), 8, (0, 0, 255), -1)
        out.append(img)
    return out


def read_all(path):
    cap = cv2.VideoCapture(str(path))
    got = []
    while True:
        ok, img = cap.read()
        if not ok:
            break
        got.append(img)
    fps = cap.get(cv2.CAP_PROP_FPS)
    cap.release()
    return got, fps


def header_claims(path):
    """What the AVI header says: RIFF size, avih total frames, strh length, movi LIST size,
    and the sizes they must equal for a file of this length."""
    data = path.read_bytes()
    avih, strh = data.index(b"avih") + 8, data.index(b"strh") + 8
    movi_list = data.index(b"movi") - 8
    claimed = {"riff": struct.unpack_from("<I", data, 4)[0],
               "avih_frames": struct.unpack_from("<I", data, avih + 16)[0],
               "strh_length": struct.unpack_from("<I", data, strh + 32)[0],
               "movi": struct.unpack_from("<I", data, movi_list + 4)[0]}
    return claimed, {"riff": len(data) - 8, "movi": len(data) - movi_list - 8}


def test_avi_round_trip_through_opencv(tmp_path):
    src = frames(30)
    w = MjpegAviWriter(tmp_path / "a.avi", 60.0, 160, 120)
    for f in src:
        w.write(f)
    w.close()
    got, fps = read_all(tmp_path / "a.avi")
    assert len(got) == 30 and fps == 60.0
    for a, b in zip(src, got):
        assert np.abs(a.astype(int) - b.astype(int)).mean() < 2.0


def test_synced_file_without_close_is_still_readable(tmp_path):
    w = MjpegAviWriter(tmp_path / "cut.avi", 30.0, 160, 120)
    for f in frames(12):
        w.write(f)
    w.sync()
    shutil.copy(tmp_path / "cut.avi", tmp_path / "copy.avi")  # as a killed process leaves it
    got, _ = read_all(tmp_path / "copy.avi")
    assert len(got) == 12
    # players that trust the header (frame count, seeking) need the sizes sync() patched
    claimed, actual = header_claims(tmp_path / "copy.avi")
    assert claimed == {"riff": actual["riff"], "avih_frames": 12, "strh_length": 12,
                       "movi": actual["movi"]}
    cap = cv2.VideoCapture(str(tmp_path / "copy.avi"))
    assert cap.get(cv2.CAP_PROP_FRAME_COUNT) == 12
    cap.release()
    w.close()


def test_an_existing_video_is_never_overwritten(tmp_path):
    (tmp_path / "old.avi").write_bytes(b"another recording")
    with pytest.raises(FileExistsError):
        MjpegAviWriter(tmp_path / "old.avi", 30.0, 160, 120)
    assert (tmp_path / "old.avi").read_bytes() == b"another recording"


@pytest.mark.parametrize("existing", ["t.avi", "t.timestamps.csv"])
def test_video_sink_reports_an_existing_file_and_leaves_it(tmp_path, existing):
    (tmp_path / existing).write_text("another recording")
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.timestamps.csv", 50.0)
    for i, f in enumerate(frames(3)):
        sink.write(f, i)
    sink.close()
    assert sink.error == f"{tmp_path / existing}: already exists, not overwritten"
    assert (tmp_path / existing).read_text() == "another recording"


def test_video_sink_writes_video_and_timestamps(tmp_path):
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.timestamps.csv", 50.0)
    for i, f in enumerate(frames(10)):
        sink.write(f, 1_000_000 * i)
    sink.close()
    assert sink.error is None
    assert (tmp_path / "t.timestamps.csv").read_text().splitlines()[:3] == ["frame,t_ns", "0,0", "1,1000000"]
    assert len(read_all(tmp_path / "t.avi")[0]) == 10


def test_video_sink_reports_a_size_change_without_blocking(tmp_path):
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.csv", 50.0)
    sink.write(frames(1)[0], 0)
    sink.write(np.zeros((10, 10, 3), np.uint8), 1)
    sink.write(frames(1)[0], 2)
    sink.close()
    assert "frame is 10x10" in sink.error


def test_an_avi_stops_cleanly_at_its_4_gib_limit(tmp_path, monkeypatch):
    """struct.error escaped past 4 GiB, killed the video thread silently and left no index."""
    from edge_agent import avi

    one = len(cv2.imencode(".jpg", frames(1)[0], [cv2.IMWRITE_JPEG_QUALITY, 90])[1])
    monkeypatch.setattr(avi, "MAX_FILE_BYTES", 4096 + 6 * (one + 40))  # room for a few frames
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.csv", 50.0)
    for i, f in enumerate(frames(20)):
        sink.write(f, i)
    sink.close()
    assert "4 GiB limit of an AVI file" in sink.error
    stored, _ = read_all(tmp_path / "t.avi")
    assert 0 < len(stored) < 20
    assert (tmp_path / "t.avi").stat().st_size <= avi.MAX_FILE_BYTES


def test_a_lagging_encoder_still_syncs_the_header_and_timestamps(tmp_path, monkeypatch):
    """Synced only when the queue ran empty, a slower encoder left a killed process with a
    0-frame header and an empty timestamps file."""
    from edge_agent import video

    monkeypatch.setattr(video, "SYNC_INTERVAL_S", 0.05)
    real_write = MjpegAviWriter.write
    monkeypatch.setattr(MjpegAviWriter, "write",
                        lambda self, image: (time.sleep(0.02), real_write(self, image)))
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.csv", 50.0)
    for i, f in enumerate(frames(40)):
        sink.write(f, i)  # queued at once: the queue is empty only at the very end
    time.sleep(0.4)
    assert len((tmp_path / "t.csv").read_text().splitlines()) > 5
    assert header_claims(tmp_path / "t.avi")[0]["avih_frames"] > 5
    sink.close()


def test_frames_past_the_queue_bound_are_left_out_and_the_video_holds_what_it_lists(
        tmp_path, monkeypatch):
    """Unbounded, an encoder slower than the camera kept every frame of the trial in memory."""
    from edge_agent import video

    batch = frames(40)
    monkeypatch.setattr(video, "MAX_QUEUED_BYTES", 5 * batch[0].nbytes)
    real_write = MjpegAviWriter.write
    monkeypatch.setattr(MjpegAviWriter, "write",
                        lambda self, image: (time.sleep(0.01), real_write(self, image)))
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.csv", 50.0)
    for i, f in enumerate(batch):
        sink.write(f, 1000 * i)
    sink.close()
    assert sink.error is None
    assert 30 <= sink.n_left_out < 40
    rows = [tuple(map(int, line.split(","))) for line in
            (tmp_path / "t.csv").read_text().splitlines()[1:]]
    assert [frame for frame, _ in rows] == list(range(40 - sink.n_left_out))  # the video's own
    stored, _ = read_all(tmp_path / "t.avi")
    assert len(stored) == len(rows)
    for k, (_, t_ns) in enumerate(rows):  # each row's stamp is that of the frame it holds
        diffs = [np.abs(stored[k].astype(int) - f).mean() for f in batch]
        assert int(np.argmin(diffs)) == t_ns // 1000


def test_a_failed_video_keeps_taking_frames_without_holding_them(tmp_path):
    (tmp_path / "t.avi").write_bytes(b"another recording's")
    sink = VideoSink(tmp_path / "t.avi", tmp_path / "t.csv", 50.0)
    for i, f in enumerate(frames(20)):
        sink.write(f, i)
    sink.close()
    assert "already exists" in sink.error
    assert sink._queued_bytes == 0  # drained: the frames are not held
