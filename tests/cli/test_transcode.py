"""`lab transcode`: videos of a small recorded session, verified and recorded on the camera
groups; refusals (existing output, wrong camera, no frames, unclosed recording, missing
ffmpeg or encoder) change nothing."""

from __future__ import annotations

import hashlib
import os
import subprocess
import sys
import textwrap
from pathlib import Path

import h5py
import numpy as np
import pytest

import acq.transcode as tc
import acq.video_writer as vw
from acq.frame_writer import FrameWriter
from acq.transcode import transcode_session
from acq.video_writer import CODECS, count_video_frames, read_video_frames
from lab.cli.main import run
from lab.cli.transcode import Codec
from lab.errors import (
    DataLossError,
    DependencyError,
    MissingDataError,
    RunExistsError,
    SessionError,
)
from lab.session import Session

ROOT = Path(__file__).resolve().parents[2]
SHAPES = {"cam0": (48, 64), "cam1": (32, 40)}
FRAMES = {"cam0": 45, "cam1": 30}
CAM = "/acquisition/cameras"


def frame(cam: str, i: int) -> np.ndarray:
    """Gradient plus a moving square; cam1 adds noise (hard for a codec, easy to compare)."""
    height, width = SHAPES[cam]
    rows, cols = np.mgrid[0:height, 0:width]
    img = (rows * 150 // height + cols * 70 // width).astype(np.uint8)
    img[4 + i % (height - 12):12 + i % (height - 12), 6:14] = 250
    if cam == "cam1":
        img ^= np.random.default_rng(i).integers(0, 8, img.shape, dtype=np.uint8)
    img[0, 0] = i
    return img


def make_session(path: Path, frames: dict[str, int] = FRAMES) -> Path:
    Session.create(path, rig_toml='name = "test"\n').close()
    with FrameWriter(path, {cam: SHAPES.get(cam, (16, 16)) for cam in frames}, buffer_frames=8) as writer:
        for cam, n in frames.items():
            for i in range(n):
                writer.append(cam, frame(cam, i), i + 1, i * 10_000_000, i)  # 100 Hz camera clock
    return path


@pytest.fixture
def session(tmp_path: Path) -> Path:
    return make_session(tmp_path / "rec.h5")


def stored(path: Path, cam: str) -> np.ndarray:
    with h5py.File(path, "r") as file:
        return file[f"{CAM}/{cam}/frames"][:]


def sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def snapshot(folder: Path) -> dict[str, str]:
    return {p.name: sha256(p) for p in sorted(folder.iterdir()) if p.is_file()}


def test_codec_choices_match_the_library() -> None:
    assert {c.value for c in Codec} == set(CODECS)


def test_ffv1_videos_are_written_verified_and_recorded(session: Path,
                                                       capsys: pytest.CaptureFixture[str]) -> None:
    raw = {cam: stored(session, cam) for cam in SHAPES}
    assert run(["-q", "transcode", str(session)]) == 0
    out = capsys.readouterr().out
    with Session.open(session) as s:
        for cam, n in FRAMES.items():
            video = session.parent / f"rec.{cam}.ffv1.mkv"
            assert f"{cam}: {video}" in out and "every frame identical" in out
            attrs = s.read_attrs(f"{CAM}/{cam}")
            assert attrs["video_file"] == video.name
            assert attrs["video_sha256"] == sha256(video)
            assert attrs["codec"] == "ffv1" and attrs["video_frames"] == n
            assert attrs["video_verified"] is True
            assert count_video_frames(video) == n
            np.testing.assert_array_equal(read_video_frames(video), raw[cam])
        record = s.provenance()[-1]
        assert record["command"] == "transcode" and record["parameters"]["codec"] == "ffv1"
        assert record["outputs"] == [f"{CAM}/cam0", f"{CAM}/cam1"]
    for cam in SHAPES:  # the raw frames are untouched
        np.testing.assert_array_equal(stored(session, cam), raw[cam])
    assert not [p for p in session.parent.iterdir() if p.name.startswith(".")]  # no temp files


def test_small_blocks_and_magicyuv(session: Path) -> None:
    results = transcode_session(session, cameras=["cam0"], codec="magicyuv", block_frames=7)
    assert [(r.camera, r.frames, r.verified) for r in results] == [("cam0", 45, True)]
    np.testing.assert_array_equal(read_video_frames(results[0].path), stored(session, "cam0"))


def test_x264_into_another_folder(session: Path) -> None:
    assert run(["-q", "transcode", str(session), "--codec", "x264", "--camera", "cam0",
                "--out-dir", str(session.parent / "videos")]) == 0
    video = session.parent / "videos" / "rec.cam0.x264.mp4"
    with Session.open(session) as s:
        attrs = s.read_attrs(f"{CAM}/cam0")
        assert "video_file" not in s.read_attrs(f"{CAM}/cam1")
    assert attrs["video_file"] == "videos/rec.cam0.x264.mp4"
    assert attrs["video_sha256"] == sha256(video) and attrs["video_frames"] == 45
    assert 0 < attrs["video_mean_abs_error"] < 1.5
    assert count_video_frames(video) == 45


def test_existing_output_or_record_is_refused_unless_overwrite(session: Path,
                                                               capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "transcode", str(session), "--camera", "cam1"]) == 0
    capsys.readouterr()
    before, session_sha = snapshot(session.parent), sha256(session)
    video = session.parent / "rec.cam1.ffv1.mkv"
    assert run(["-q", "transcode", str(session), "--camera", "cam1"]) == RunExistsError.exit_code
    assert str(video) in capsys.readouterr().err
    assert snapshot(session.parent) == before and sha256(session) == session_sha
    # the record alone also blocks (another codec would replace it)
    video.unlink()
    assert run(["-q", "transcode", str(session), "--camera", "cam1", "--codec", "magicyuv"]) \
        == RunExistsError.exit_code
    assert "already records video_file 'rec.cam1.ffv1.mkv'" in capsys.readouterr().err
    assert not (session.parent / "rec.cam1.magicyuv.mkv").exists()
    assert run(["-q", "transcode", str(session), "--camera", "cam1", "--codec", "magicyuv",
                "--overwrite", "--no-verify"]) == 0
    with Session.open(session) as s:
        attrs = s.read_attrs(f"{CAM}/cam1")
    assert attrs["codec"] == "magicyuv" and attrs["video_verified"] is False
    assert attrs["video_sha256"] == sha256(session.parent / "rec.cam1.magicyuv.mkv")


def test_wrong_camera_lists_the_cameras(session: Path, capsys: pytest.CaptureFixture[str]) -> None:
    assert run(["-q", "transcode", str(session), "--camera", "cam7"]) == MissingDataError.exit_code
    err = capsys.readouterr().err
    assert "no camera 'cam7'" in err and "['cam0', 'cam1']" in err
    assert not list(session.parent.glob("*.mkv"))


def test_no_frames(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bare = tmp_path / "bare.h5"
    Session.create(bare).close()
    assert run(["-q", "transcode", str(bare)]) == MissingDataError.exit_code
    err = capsys.readouterr().err
    assert f"session '{bare}' has no frames to transcode" in err and "no cameras" in err
    empty = make_session(tmp_path / "empty.h5", {"camA": 0, "camB": 0})
    assert run(["-q", "transcode", str(empty)]) == MissingDataError.exit_code
    assert "camera(s) ['camA', 'camB'] have no stored frames" in capsys.readouterr().err
    mixed = make_session(tmp_path / "mixed.h5", {"cam0": 5, "camB": 0})
    assert run(["-q", "transcode", str(mixed), "--camera", "camB"]) == MissingDataError.exit_code
    assert run(["-q", "transcode", str(mixed)]) == 0  # the camera without frames is skipped
    assert [p.name for p in tmp_path.glob("*.mkv")] == ["mixed.cam0.ffv1.mkv"]


def test_missing_ffmpeg_or_encoder(session: Path, monkeypatch: pytest.MonkeyPatch,
                                   capsys: pytest.CaptureFixture[str]) -> None:
    before = sha256(session)

    def no_ffmpeg() -> str:
        raise DependencyError("ffmpeg is needed to write and read videos but was not found")

    with monkeypatch.context() as m:
        m.setattr(vw, "find_ffmpeg", no_ffmpeg)
        assert run(["-q", "transcode", str(session)]) == DependencyError.exit_code
        assert "ffmpeg is needed" in capsys.readouterr().err
    monkeypatch.setattr(vw, "available_encoders", lambda exe: frozenset({"ffv1", "magicyuv"}))
    assert run(["-q", "transcode", str(session), "--codec", "x264"]) == DependencyError.exit_code
    assert "no 'libx264' encoder" in capsys.readouterr().err
    assert sha256(session) == before and not list(session.parent.glob("*.mp4"))


def test_a_failed_verification_leaves_nothing(session: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    real = tc.iter_video_frames

    def corrupt(path: Path, **kw: int):  # type: ignore[no-untyped-def]
        for k, block in enumerate(real(path, **kw)):
            if k == 0:
                block = block.copy()
                block[-1, 5, 5] ^= 1
            yield block

    monkeypatch.setattr(tc, "iter_video_frames", corrupt)
    before = sha256(session)
    with pytest.raises(DataLossError, match="decoded frame 44 differs"):
        transcode_session(session, cameras=["cam0"], block_frames=64)
    assert sha256(session) == before
    assert not [p for p in session.parent.iterdir() if p.suffix == ".mkv" or p.name.startswith(".")]


KILLED = textwrap.dedent("""
    import os, sys
    import numpy as np
    sys.path.insert(0, {root!r})
    from acq.frame_writer import FrameWriter
    writer = FrameWriter({path!r}, {{"cam0": (16, 24)}}, buffer_frames=4)
    for i in range(10):
        writer.append("cam0", np.full((16, 24), i, np.uint8), i, i, i)
    writer.flush()
    os._exit(0)  # like a killed recorder: the SWMR flag stays set
""")


def test_an_unclosed_recording_asks_for_recovery(tmp_path: Path,
                                                 capsys: pytest.CaptureFixture[str]) -> None:
    path = tmp_path / "killed.h5"
    Session.create(path).close()
    subprocess.run([sys.executable, "-c", KILLED.format(root=str(ROOT), path=str(path))],
                   check=True, env={**os.environ, "PYTHONPATH": str(ROOT)})
    assert run(["-q", "transcode", str(path)]) == SessionError.exit_code
    err = capsys.readouterr().err
    assert "still marked as being recorded" in err and "recover_recording" in err
    assert not list(tmp_path.glob("*.mkv"))
    from acq.frame_writer import recover_recording

    recover_recording(path)
    assert run(["-q", "transcode", str(path)]) == 0
    assert count_video_frames(tmp_path / "killed.cam0.ffv1.mkv") == 10


def test_a_codec_that_cannot_store_a_camera_is_refused_first(tmp_path: Path,
                                                             capsys: pytest.CaptureFixture[str]) -> None:
    path = make_session(tmp_path / "odd.h5", {"cam0": 4})
    with h5py.File(path, "r+") as file:  # a test-only odd-sized camera (never done by kinelab)
        file.create_dataset(f"{CAM}/camZ/frames", data=np.zeros((2, 15, 21), np.uint8))
    assert run(["-q", "transcode", str(path), "--codec", "x264"]) == 5
    assert "camera 'camZ'" in capsys.readouterr().err
    assert not list(tmp_path.glob("*.mp4"))


def test_cameras_done_before_a_failure_are_kept_and_recorded(session: Path,
                                                             monkeypatch: pytest.MonkeyPatch) -> None:
    real = tc.iter_video_frames

    def corrupt_cam1(path: Path, **kw: int):  # type: ignore[no-untyped-def]
        for block in real(path, **kw):
            yield block[:-1] if ".cam1." in Path(path).name else block

    monkeypatch.setattr(tc, "iter_video_frames", corrupt_cam1)
    with pytest.raises(DataLossError, match="camera 'cam1'.* decodes to 29 frame"):
        transcode_session(session)
    with Session.open(session) as s:
        assert s.read_attrs(f"{CAM}/cam0")["video_sha256"] == sha256(session.parent / "rec.cam0.ffv1.mkv")
        assert "video_file" not in s.read_attrs(f"{CAM}/cam1")
        record = s.provenance()[-1]
    assert record["status"] == "failed" and record["parameters"]["videos"] == {"cam0": "rec.cam0.ffv1.mkv"}
    assert not (session.parent / "rec.cam1.ffv1.mkv").exists()
