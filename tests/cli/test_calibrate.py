"""`lab calibrate`: board printing, ChArUco calibration of the simulated rig from a rendered
board recording (checked against the true cameras), refusals of bad input, export and import.

One small board recording (24 synchronised views x 4 cameras) is rendered once per module and
reused; every calibration detects in this process (``--processes 1``) except the one test that
checks a detection pool stores the same corners.
"""

from __future__ import annotations

import contextlib
import io
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from lab.cli.main import run
from lab.errors import ConfigError, InputDataError, SessionError
from lab.rig import load_rig
from lab.session import Session
from lab.workflows.board_recording import FLOOR_VIEW, FLOOR_VIEWS, simulate_board_recording
from lab.workflows.calibration import detect_board
from lab.workflows.simulation import cameras_from_rig
from recon.calibration.session_io import read_board_detections
from recon.camera import CameraSet
from recon.projection import project
from recon.session_io import read_calibration
from recon.triangulation import triangulate

ROOT = Path(__file__).resolve().parents[2]
SIM_RIG = ROOT / "rigs" / "sim-4cam.toml"
VIEWS = 24
#: Board poses of this seed give camera centres within ~2 mm of the truth (seeds 0-7: 1.7 to 5.7 mm).
SEED = 4
CAMERAS = ("cam0", "cam1", "cam2", "cam3")
USAGE = 2


def _lab(*args: str) -> int:
    return run(["-q", *map(str, args)])


def _floor(views: tuple[int, ...] = FLOOR_VIEWS) -> list[object]:
    return [part for view in views for part in ("--floor-view", view)]


def _images(folders: dict[str, Path], **replace: Path | None) -> list[str]:
    """``--images CAM=FOLDER`` for every camera; ``replace`` swaps (None: drops) cameras."""
    chosen = {**folders, **replace}
    return [part for camera, folder in chosen.items() if folder is not None
            for part in ("--images", f"{camera}={folder}")]


def _runs(path: Path, kind: str) -> list[str]:
    with Session.open(path) as s:
        return sorted(s.runs(kind))


def _assert_same_cameras(a: CameraSet, b: CameraSet, atol: float) -> None:
    assert a.names == b.names
    for field in ("focal_px", "principal_point_px", "distortion", "rotation", "translation_mm"):
        np.testing.assert_allclose(getattr(a, field), getattr(b, field), rtol=0, atol=atol, err_msg=field)
    assert [c.image_size for c in a] == [c.image_size for c in b]


@pytest.fixture(scope="module")
def rig():
    return load_rig(SIM_RIG)


@pytest.fixture(scope="module")
def recording(rig, tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """The board rendered through the true cameras: views 0-2 flat on the floor, 21 held views."""
    folders = simulate_board_recording(rig, tmp_path_factory.mktemp("board") / "recording", views=VIEWS, seed=SEED)
    assert list(folders) == list(CAMERAS)
    return folders


@pytest.fixture(scope="module")
def base(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("base") / "session.h5"
    assert _lab("simulate", "--rig", SIM_RIG, "-n", 20, "--labels", 0, "--seed", 5, "--out", path) == 0
    return path


@pytest.fixture(scope="module")
def calibrated(base: Path, recording: dict[str, Path], tmp_path_factory: pytest.TempPathFactory
               ) -> tuple[Path, str]:
    """The session calibrated from the recording (run once; its stdout kept). Read only."""
    path = tmp_path_factory.mktemp("calibrated") / "session.h5"
    shutil.copy(base, path)
    buffer = io.StringIO()
    with contextlib.redirect_stdout(buffer):
        code = _lab("calibrate", "run", path, *_images(recording), *_floor(), "--processes", 1)
    assert code == 0, buffer.getvalue()
    return path, buffer.getvalue()


@pytest.fixture()
def session(base: Path, tmp_path: Path) -> Path:
    """A fresh copy of the uncalibrated session."""
    path = tmp_path / "session.h5"
    shutil.copy(base, path)
    return path


@pytest.fixture()
def solved(calibrated: tuple[Path, str], tmp_path: Path) -> Path:
    """A fresh copy of the calibrated session."""
    path = tmp_path / "solved.h5"
    shutil.copy(calibrated[0], path)
    return path


# ------------------------------------------------------------------------------ lab calibrate run


def test_calibration_recovers_the_true_cameras(calibrated: tuple[Path, str], rig) -> None:
    path, out = calibrated
    assert "pre-flight: usable board views per camera" in out and "views shared" in out
    assert "/calibration/board: 4 cameras calibrated" in out and "cameras in the arena frame (mm, z up)" in out
    truth = cameras_from_rig(rig)
    with Session.open(path) as s:
        cameras = read_calibration(s, "board")
        attrs = s.read_attrs("/calibration/board")
        per_camera = s.read_array("/calibration/board/per_camera")
        used = s.read_array("/calibration/board/used_corners").data
        stored_truth = read_calibration(s, "truth")
        records = s.provenance()[-2:]
    _assert_same_cameras(stored_truth, truth, 1e-9)  # the simulated session's own cameras are the rig's
    assert cameras.names == CAMERAS
    np.testing.assert_array_less(np.abs(cameras.focal_px / truth.focal_px - 1), 0.005)
    # 24 views cover a third of each image: the principal point is the loosest parameter
    np.testing.assert_array_less(np.abs(cameras.principal_point_px - truth.principal_point_px), 10.0)
    centre_error = np.linalg.norm(cameras.centres_mm - truth.centres_mm, axis=1)
    assert centre_error.max() < 3.0, centre_error
    axis_error = np.degrees(np.arccos(np.clip(np.sum(
        cameras.rotation[:, 2] * truth.rotation[:, 2], axis=1), -1, 1)))
    assert axis_error.max() < 0.5, axis_error  # tied to the principal point (6 px ~ 0.27 deg)
    # the stored run: statistics, frame, provenance of the solve
    assert attrs["median_px"] < 0.3 and attrs["rms_px"] < 0.5 and attrs["frame"] == "arena"
    assert list(attrs["floor_views"]) == list(FLOOR_VIEWS) and attrs["board_detection_run"] == "/board_detection/board"
    assert attrs["reference_camera"] in CAMERAS and attrs["source"] == "lab calibrate"
    assert json.loads(attrs["board"]) == rig.calibration_board.model_dump()
    assert per_camera.data.shape == (4, 4) and per_camera.dims == ("camera", "statistic")
    assert list(per_camera.attrs["stat_names"]) == ["count", "mean", "median", "rms"]
    np.testing.assert_array_equal(per_camera.data[:, 0], used)
    assert (used > 200).all() and (per_camera.data[:, 2] < 0.3).all()
    assert [(r["command"], r["outputs"], r["status"]) for r in records] == [
        ("calibrate detect", ["/board_detection/board"], "ok"), ("calibrate", ["/calibration/board"], "ok")]
    assert records[1]["parameters"]["floor_views"] == list(FLOOR_VIEWS)
    # the report images, beside the session by default
    report = path.with_name("session-calibration")
    for camera in CAMERAS:
        for kind in ("coverage", "residuals"):
            image = cv2.imread(str(report / f"{kind}-{camera}.png"))
            assert image is not None and image.size > 0, (kind, camera)
    assert f"report images: {report}/" in out


def test_the_board_detections_are_stored(calibrated: tuple[Path, str], recording: dict[str, Path]) -> None:
    path, _ = calibrated
    with Session.open(path) as s:
        observations, board, frames, name = read_board_detections(s, "board")
        attrs = s.read_attrs("/board_detection/board")
    assert name == "board" and observations.camera_names == CAMERAS and observations.view_count == VIEWS
    np.testing.assert_array_equal(frames, np.arange(VIEWS))
    assert list(attrs["sources"]) == [str(recording[c]) for c in CAMERAS] and attrs["frame_step"] == 1
    assert board.dictionary == "DICT_4X4_50" and board.squares_x == 5 and board.squares_y == 7
    # every camera sees the whole board on the floor (24 corners of a 5x7 board)
    floor = observations.view == FLOOR_VIEW
    assert np.bincount(observations.camera[floor], minlength=4).tolist() == [24] * 4


def test_stored_detections_re_solve_without_recordings(solved: Path, capsys: pytest.CaptureFixture[str]) -> None:
    with Session.open(solved) as s:
        before = read_calibration(s, "board")
    assert _lab("calibrate", "run", solved, "--detections", "board", *_floor(), "--overwrite") == 0
    assert "/calibration/board: 4 cameras calibrated" in capsys.readouterr().out
    with Session.open(solved) as s:
        after = read_calibration(s, "board")
    _assert_same_cameras(after, before, 1e-6)
    assert _runs(solved, "board_detection") == ["board"] and _runs(solved, "calibration") == ["board", "truth"]


def test_one_floor_view_moves_the_same_rig_into_the_arena(solved: Path, rig) -> None:
    """``--floor-view 0`` alone: the same solve, rigidly moved (the floor plane from one board)."""
    assert _lab("calibrate", "run", solved, "--detections", "board", "--floor-view", FLOOR_VIEW,
                "--name", "single") == 0
    with Session.open(solved) as s:
        single, three = read_calibration(s, "single"), read_calibration(s, "board")
        assert list(s.read_attrs("/calibration/single")["floor_views"]) == [FLOOR_VIEW]
    for field in ("focal_px", "principal_point_px", "distortion"):
        np.testing.assert_allclose(getattr(single, field), getattr(three, field), rtol=0, atol=1e-6)
    distances = [np.linalg.norm(c.centres_mm[:, None] - c.centres_mm[None], axis=-1) for c in (single, three)]
    np.testing.assert_allclose(*distances, rtol=0, atol=1e-6)
    assert np.linalg.norm(single.centres_mm - cameras_from_rig(rig).centres_mm, axis=1).max() < 6.0


def test_a_detection_pool_stores_the_same_corners(solved: Path, recording: dict[str, Path]) -> None:
    """Two worker processes on every third frame find exactly the corners found in this process."""
    run_path, _ = detect_board(solved, recording, step=3, name="pool", processes=2)
    assert run_path == "/board_detection/pool"
    with Session.open(solved) as s:
        pool, _, pool_frames, _ = read_board_detections(s, "pool")
        serial, _, _, _ = read_board_detections(s, "board")
    np.testing.assert_array_equal(pool_frames, np.arange(0, VIEWS, 3))
    rows = serial.view % 3 == 0
    np.testing.assert_array_equal(pool.camera, serial.camera[rows])
    np.testing.assert_array_equal(pool.view, serial.view[rows] // 3)
    np.testing.assert_array_equal(pool.corner, serial.corner[rows])
    np.testing.assert_array_equal(pool.uv_px, serial.uv_px[rows])


# ------------------------------------------------------------------------------ downstream use


def test_the_calibration_is_a_normal_calibration_run(calibrated: tuple[Path, str]) -> None:
    """The simulated animal's true markers project through the calibrated cameras where the true
    cameras put them, and triangulate back onto themselves."""
    path, _ = calibrated
    with Session.open(path) as s:
        cameras = read_calibration(s, "board")
        latest = read_calibration(s)  # the newest run is the calibration, as reconstruct would pick
        truth = read_calibration(s, "truth")
        markers = s.read_array("/ground_truth/sim/markers").data
    _assert_same_cameras(latest, cameras, 0.0)
    expected = project(markers, truth)
    visible = np.all(np.isfinite(expected), axis=-1)
    for c, camera in enumerate(truth):
        visible[..., c] &= camera.is_inside_image(expected[..., c, :])
    got = project(markers, cameras)
    error = np.linalg.norm(got - expected, axis=-1)[visible]
    assert visible.sum() > 0.5 * visible.size
    assert np.isfinite(error).all() and np.percentile(error, 99) < 0.5 and error.max() < 1.0
    points = triangulate(np.where(visible[..., None], expected, np.nan), cameras)
    found = np.all(np.isfinite(points), axis=-1)
    assert found.mean() > 0.9
    distance = np.linalg.norm(points[found] - markers[found], axis=-1)
    assert np.median(distance) < 1.0 and np.percentile(distance, 99) < 3.0


# ------------------------------------------------------------------------------ refusals


def _fail(capsys: pytest.CaptureFixture[str], args: list[object], code: int, *fragments: str) -> tuple[str, str]:
    """Run ``lab`` expecting ``code`` and ``fragments`` in stderr; returns (stderr, stdout)."""
    capsys.readouterr()
    assert _lab(*args) == code
    captured = capsys.readouterr()
    err = " ".join(captured.err.split())
    for fragment in fragments:
        assert fragment in err, (fragment, captured.err)
    assert "Traceback" not in captured.err + captured.out
    return err, captured.out


@pytest.mark.parametrize("case", ["missing", "unknown", "shorter", "empty", "not-a-video", "blank"])
def test_bad_recordings_are_refused(case: str, session: Path, recording: dict[str, Path], tmp_path: Path,
                                    capsys: pytest.CaptureFixture[str]) -> None:
    detections_written = []
    if case == "missing":
        args, fragments = _images(recording, cam3=None), ["no calibration recording for camera(s) ['cam3']"]
    elif case == "unknown":
        args = _images(recording, cam9=recording["cam3"])
        fragments = ["recordings given for ['cam9'], which the rig does not have"]
    elif case == "shorter":
        short = tmp_path / "short"
        shutil.copytree(recording["cam2"], short)
        max(short.iterdir()).unlink()  # the last frame
        args = _images(recording, cam2=short)
        fragments = ["different lengths", f"'cam2': {VIEWS - 1}", "synchronised"]
    elif case == "empty":
        (tmp_path / "empty").mkdir()
        (tmp_path / "empty" / "notes.txt").write_text("no images here")
        args, fragments = _images(recording, cam1=tmp_path / "empty"), ["camera 'cam1'", "holds no images"]
    elif case == "not-a-video":
        (tmp_path / "cam1.mp4").write_text("not a video")
        args = _images(recording, cam1=tmp_path / "cam1.mp4")
        fragments = ["camera 'cam1'", "is not a video OpenCV can read"]
    else:  # the last camera never sees the board: the pre-flight names it (the detections are kept)
        blank = tmp_path / "blank"
        blank.mkdir()
        for image in recording["cam3"].iterdir():
            cv2.imwrite(str(blank / image.name), np.full((1024, 1280), 120, np.uint8))
        args = _images(recording, cam3=blank)
        fragments = ["cannot calibrate: camera 'cam3' has 0 board detections", "['cam3']"]
        detections_written = ["board"]
    err, out = _fail(capsys, ["calibrate", "run", session, *args, "--processes", 1], InputDataError.exit_code,
                     *fragments)
    if case == "blank":  # the pre-flight table is shown before the refusal; only cam3 is blamed
        assert "cam3: 0 views, - corners, 0% of the image" in out and "camera 'cam0' has" not in err
    assert _runs(session, "calibration") == ["truth"]
    assert _runs(session, "board_detection") == detections_written


def test_a_camera_blind_to_the_board_is_named_when_searched_first(session: Path, recording: dict[str, Path],
                                                                    tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str]) -> None:
    blank = tmp_path / "blank"
    blank.mkdir()
    for image in sorted(recording["cam0"].iterdir())[::4]:
        cv2.imwrite(str(blank / image.name), np.zeros((1024, 1280), np.uint8))
    others = {camera: tmp_path / camera for camera in CAMERAS[1:]}
    for camera, folder in others.items():
        folder.mkdir()
        for image in sorted(recording[camera].iterdir())[::4]:
            shutil.copy(image, folder / image.name)
    _fail(capsys, ["calibrate", "run", session, *_images({"cam0": blank, **others}), "--processes", 1],
          ConfigError.exit_code, f"camera 'cam0' ('{blank}')", "was never seen", "is the board in view")
    assert _runs(session, "calibration") == ["truth"] and _runs(session, "board_detection") == []


def test_a_board_definition_that_does_not_match_is_refused(recording: dict[str, Path], tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    text = SIM_RIG.read_text()
    assert 'dictionary = "DICT_4X4_50"' in text
    other_rig = tmp_path / "rig-5x5.toml"
    other_rig.write_text(text.replace('dictionary = "DICT_4X4_50"', 'dictionary = "DICT_5X5_50"'))
    path = tmp_path / "session.h5"
    assert _lab("simulate", "--rig", other_rig, "-n", 5, "--labels", 0, "--out", path) == 0
    _fail(capsys, ["calibrate", "run", path, *_images(recording), "--step", 3, "--processes", 1],
          ConfigError.exit_code, "camera 'cam0'", "no ArUco marker of dictionary 'DICT_5X5_50'",
          'set dictionary = "DICT_4X4_50"')
    assert _runs(path, "calibration") == ["truth"] and _runs(path, "board_detection") == []


def test_a_floor_view_that_does_not_exist(solved: Path, capsys: pytest.CaptureFixture[str]) -> None:
    _fail(capsys, ["calibrate", "run", solved, "--detections", "board", *_floor((999,)), "--name", "other"],
          InputDataError.exit_code, "--floor-view 999: the recording has views 0..23")
    assert _runs(solved, "calibration") == ["board", "truth"]


def test_existing_runs_need_overwrite(solved: Path, recording: dict[str, Path],
                                      capsys: pytest.CaptureFixture[str]) -> None:
    with Session.open(solved) as s:
        steps = len(s.provenance())
    for args in (_images(recording), ["--detections", "board"]):
        _fail(capsys, ["calibrate", "run", solved, *args, "--processes", 1], SessionError.exit_code,
              "already has a calibration run 'board'", "--overwrite")
    with Session.open(solved) as s:
        assert len(s.provenance()) == steps


def test_wrong_command_lines(session: Path, recording: dict[str, Path], capsys: pytest.CaptureFixture[str]) -> None:
    for args, fragment in (
            (["--images", "cam0"], "expected CAMERA=PATH"),
            ([*_images(recording), "--video", f"cam0={recording['cam0']}"], "has both --video and --images"),
            ([*_images(recording), "--detections", "board"], "not both"),
            (["--images", f"cam0={recording['cam0']}", "--images", f"cam0={recording['cam1']}"], "given twice")):
        _fail(capsys, ["calibrate", "run", session, *args], USAGE, fragment)
    _fail(capsys, ["calibrate", "run", session, "--floor-view", 0], SessionError.exit_code,
          "has no board detections", "--images CAMERA=FOLDER")
    assert _runs(session, "calibration") == ["truth"] and _runs(session, "board_detection") == []


# ------------------------------------------------------------------------------ lab calibrate board


def test_board_png_and_pdf(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png, pdf = tmp_path / "board.png", tmp_path / "board.pdf"
    assert _lab("calibrate", "board", "--rig", SIM_RIG, "--out", png, "--dpi", 100) == 0
    assert "the pattern measures 200 x 280 mm when printed at 100 %" in capsys.readouterr().out
    data = png.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[37:41] == b"pHYs"
    assert int.from_bytes(data[41:45], "big") == round(100 / 25.4 * 1000)  # pixels per metre
    image = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    ppm = 100 / 25.4
    assert image.shape == (int(np.ceil(300 * ppm)), int(np.ceil(220 * ppm)))  # 10 mm margins
    assert set(np.unique(image)) >= {0, 255}
    assert _lab("calibrate", "board", "--rig", SIM_RIG, "--out", pdf, "--margin-mm", 5) == 0
    text = pdf.read_bytes()
    assert text.startswith(b"%PDF") and text.rstrip().endswith(b"%%EOF")
    assert b"/MediaBox [0 0 595.2756 822.0472]" in text  # 210 x 290 mm in points
    bad = tmp_path / "board.jpg"
    _fail(capsys, ["calibrate", "board", "--rig", SIM_RIG, "--out", bad], InputDataError.exit_code,
          f"--out '{bad}': expected a .png or .pdf file name")
    assert not bad.exists()


# ------------------------------------------------------------------------------ export / import


def test_export_and_import(solved: Path, rig, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    from recon.formats.acm import read_acm_calibration

    with Session.open(solved) as s:
        cameras = read_calibration(s, "board")
    toml, yaml, acm = tmp_path / "calibration.toml", tmp_path / "calibration.yaml", tmp_path / "acm"
    for file_format, out in (("anipose", toml), ("opencv", yaml), ("acm", acm)):
        assert _lab("calibrate", "export", solved, "--format", file_format, "--out", out,
                    "--calibration", "board") == 0, capsys.readouterr().err
    assert toml.is_file() and yaml.is_file()
    assert (acm / "multicalibration.npy").is_file() and (acm / "origin_coord.npy").is_file()
    from_acm = read_acm_calibration(acm / "multicalibration.npy", acm / "origin_coord.npy",
                                    square_mm=rig.calibration_board.square_mm, camera_names=CAMERAS)
    _assert_same_cameras(from_acm, cameras, 1e-6)

    assert _lab("calibrate", "import", solved, toml, "--format", "anipose", "--name", "imported") == 0
    assert "/calibration/imported: 4 cameras (cam0, cam1, cam2, cam3)" in capsys.readouterr().out
    assert _lab("calibrate", "import", solved, yaml, "--format", "opencv") == 0
    with Session.open(solved) as s:
        imported = read_calibration(s, "imported")
        from_yaml = read_calibration(s, "opencv")
        assert s.read_attrs("/calibration/imported")["source"] == f"anipose:{toml}"
    _assert_same_cameras(imported, cameras, 1e-9)
    _assert_same_cameras(from_yaml, cameras, 1e-9)

    # existing files and runs are kept unless --overwrite
    before = toml.read_bytes()
    _fail(capsys, ["calibrate", "export", solved, "--format", "anipose", "--out", toml], InputDataError.exit_code,
          "already exist", "--overwrite")
    _fail(capsys, ["calibrate", "export", solved, "--format", "acm", "--out", acm], InputDataError.exit_code,
          "multicalibration.npy", "--overwrite")
    assert toml.read_bytes() == before
    _fail(capsys, ["calibrate", "import", solved, toml, "--format", "anipose", "--name", "imported"],
          SessionError.exit_code, "already has a calibration run 'imported'")
    assert _lab("calibrate", "export", solved, "--format", "anipose", "--out", toml, "--calibration", "truth",
                "--overwrite") == 0
    assert toml.read_bytes() != before
    _fail(capsys, ["calibrate", "export", solved, "--format", "opencv", "--out", tmp_path / "c.txt"],
          InputDataError.exit_code, "expected a .yaml, .yml, .xml or .json file name")

    # a file whose cameras the rig does not have
    foreign = tmp_path / "foreign.toml"
    foreign.write_text(before.decode().replace('name = "cam2"', 'name = "side"'))
    _fail(capsys, ["calibrate", "import", solved, foreign, "--format", "anipose", "--name", "foreign"],
          InputDataError.exit_code, "cameras ['side'] are not cameras of the session's rig")
    assert _runs(solved, "calibration") == ["board", "imported", "opencv", "truth"]


def test_videos_give_the_same_detections_as_image_folders(recording: dict[str, Path], session: Path,
                                                          calibrated: tuple[Path, str], tmp_path: Path) -> None:
    """The same recording as lossless FFV1 videos (what a rig records) stores identical corners."""
    videos = {}
    for camera, folder in recording.items():
        images = sorted(folder.glob("*.png"))
        first = cv2.imread(str(images[0]), cv2.IMREAD_GRAYSCALE)
        target = tmp_path / f"{camera}.mkv"
        writer = cv2.VideoWriter(str(target), cv2.VideoWriter_fourcc(*"FFV1"), 25, first.shape[::-1], isColor=False)
        if not writer.isOpened():
            pytest.skip("this OpenCV build cannot write FFV1 videos")
        for image in images:
            writer.write(cv2.imread(str(image), cv2.IMREAD_GRAYSCALE))
        writer.release()
        videos[camera] = target
    args = [part for camera, video in videos.items() for part in ("--video", f"{camera}={video}")]
    assert _lab("calibrate", "run", session, *args, *_floor(), "--processes", 1) == 0
    with Session.open(session) as s, Session.open(calibrated[0]) as reference:
        from_videos, _, frames, _ = read_board_detections(s, "board")
        from_images, _, _, _ = read_board_detections(reference, "board")
        _assert_same_cameras(read_calibration(s, "board"), read_calibration(reference, "board"), 1e-9)
    np.testing.assert_array_equal(frames, np.arange(VIEWS))
    for field in ("camera", "view", "corner", "uv_px"):
        np.testing.assert_array_equal(getattr(from_videos, field), getattr(from_images, field), err_msg=field)
