"""The "file" source: host timestamps from the CSV beside the video, else container times."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from edge_agent.plugins import default_host
from edge_agent.types import PluginContext, PluginError, SourceEnded

N_FRAMES, FPS = 12, 30


@pytest.fixture(scope="module")
def provider():
    return default_host().get("source", "file")


@pytest.fixture
def video(tmp_path) -> Path:
    path = tmp_path / "trial.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (64, 48))
    for i in range(N_FRAMES):
        writer.write(np.full((48, 64, 3), 20 * i, np.uint8))  # frame i has grey level 20·i
    writer.release()
    return path


def open_source(provider, tmp_path, **options):
    src = provider.create({"path": "trial.avi", **options},
                          PluginContext(config_dir=tmp_path, data_dir=tmp_path))
    src.open()
    return src


def read_all(src):
    frames = []
    with pytest.raises(SourceEnded):
        while len(frames) < 1000:
            frames.append(src.read(0.1))
    return frames


def test_container_times_without_a_csv(provider, tmp_path, video):
    src = open_source(provider, tmp_path)
    frames = read_all(src)
    assert len(frames) == N_FRAMES
    assert [f.seq for f in frames] == list(range(N_FRAMES))
    assert [f.t_ns for f in frames] == pytest.approx([i * 1e9 / FPS for i in range(N_FRAMES)], abs=1e3)
    assert [round(f.image.mean() / 20) for f in frames] == list(range(N_FRAMES))
    assert src.info()["timestamps"] == "container" and src.info()["width"] == 64


@pytest.mark.parametrize("csv_name", ["trial.timestamps.csv", "trial.avi.timestamps.csv"])
def test_host_timestamps_from_the_csv_beside_the_video(provider, tmp_path, video, csv_name):
    stamps = [10_000_000_000 + i * 16_000_000 + (5_000_000 if i == 4 else 0) for i in range(N_FRAMES)]
    rows = "".join(f"{i},{t}\n" for i, t in enumerate(stamps))
    (tmp_path / csv_name).write_text("frame,t_ns\n" + rows)
    src = open_source(provider, tmp_path)
    assert src.health().fps == 0 and src.health().last_frame_age_s is None  # nothing arrived yet
    frames = read_all(src)
    assert [f.t_ns for f in frames] == stamps
    health = src.health()  # the rate of the stamps handed out, not the container's nominal 30
    assert health.fps == pytest.approx((N_FRAMES - 1) * 1e9 / (stamps[-1] - stamps[0]))
    assert health.n_frames == N_FRAMES and health.last_frame_age_s is not None
    assert frames[1].device_t_ns == pytest.approx(1e9 / FPS, abs=1e3)  # container time, raw


def test_a_frame_without_a_timestamp_row_ends_the_source(provider, tmp_path, video):
    (tmp_path / "trial.timestamps.csv").write_text("frame,t_ns\n" + "".join(f"{i},{i * 1000}\n" for i in range(5)))
    assert len(read_all(open_source(provider, tmp_path))) == 5


def test_loop_keeps_time_and_sequence_increasing(provider, tmp_path, video):
    src = open_source(provider, tmp_path, loop=True)
    frames = [src.read(0.1) for _ in range(2 * N_FRAMES + 3)]
    t = np.array([f.t_ns for f in frames])
    assert np.all(np.diff(t) > 0)
    assert [f.seq for f in frames] == list(range(len(frames)))
    assert round(frames[N_FRAMES].image.mean() / 20) == 0  # back at the first frame
    assert t[N_FRAMES] - t[N_FRAMES - 1] == pytest.approx(1e9 / FPS, rel=1e-3)


def test_missing_or_unreadable_files_are_plugin_errors(provider, tmp_path):
    ctx = PluginContext(config_dir=tmp_path, data_dir=tmp_path)
    with pytest.raises(PluginError, match="no such video file"):
        provider.create({"path": "absent.avi"}, ctx)
    (tmp_path / "trial.avi").write_bytes(b"this is not a video")
    with pytest.raises(PluginError, match="trial.avi"):
        src = provider.create({"path": "trial.avi"}, ctx)
        src.open()
        src.read(0.1)


def test_malformed_timestamps_csv_names_the_line(provider, tmp_path, video):
    ctx = PluginContext(config_dir=tmp_path, data_dir=tmp_path)
    (tmp_path / "trial.timestamps.csv").write_text("frame,t_ns\n0,100\n1,abc\n")
    with pytest.raises(PluginError, match=r"trial.timestamps.csv:3"):
        provider.create({"path": "trial.avi"}, ctx)
    (tmp_path / "trial.timestamps.csv").write_text("t,frame\n0,100\n")
    with pytest.raises(PluginError, match="header"):
        provider.create({"path": "trial.avi"}, ctx)
    (tmp_path / "trial.timestamps.csv").write_bytes(b"frame,t_ns\n0,100\n1,\xff\n")
    with pytest.raises(PluginError, match=r"trial.timestamps.csv: not UTF-8 text \(byte 0xFF\)"):
        provider.create({"path": "trial.avi"}, ctx)
    (tmp_path / "trial.timestamps.csv").write_bytes(b"\xef\xbb\xbfframe,t_ns\n0,100\n")
    provider.create({"path": "trial.avi"}, ctx)  # a spreadsheet's byte-order mark is fine


def test_realtime_replay_paces_frames_on_the_host_clock(tmp_path):
    import time

    import cv2
    import numpy as np

    from edge_agent.plugins import default_host
    from edge_agent.types import PluginContext, SourceEnded

    path = tmp_path / "clip.avi"
    w = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 50.0, (64, 48))
    for i in range(10):
        w.write(np.full((48, 64, 3), i * 20, np.uint8))
    w.release()
    (tmp_path / "clip.timestamps.csv").write_text(
        "frame,t_ns\n" + "".join(f"{i},{7_000_000_000 + i * 20_000_000}\n" for i in range(10)))
    src = default_host().get("source", "file").create(
        {"path": str(path), "realtime": True}, PluginContext(config_dir=tmp_path, data_dir=tmp_path))
    src.open()
    t0 = time.monotonic_ns()
    frames = []
    while True:
        try:
            f = src.read(1.0)
        except SourceEnded:
            break
        frames.append(f)
        assert time.monotonic_ns() >= f.t_ns
    elapsed_s = (time.monotonic_ns() - t0) / 1e9
    assert len(frames) == 10 and 0.17 < elapsed_s < 0.5
    assert [f.device_t_ns for f in frames] == [7_000_000_000 + i * 20_000_000 for i in range(10)]
    assert all(b.t_ns - a.t_ns == 20_000_000 for a, b in zip(frames, frames[1:]))
