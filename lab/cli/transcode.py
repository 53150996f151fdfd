"""``lab transcode``: encode a session's stored camera frames into video files beside it."""

from __future__ import annotations

from enum import Enum
from pathlib import Path
from typing import Annotated

import typer
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

from lab.cli import console as consoles


class Codec(str, Enum):
    """Video codecs (kept equal to :data:`acq.video_writer.CODECS` by a test)."""

    ffv1 = "ffv1"
    magicyuv = "magicyuv"
    x264 = "x264"


def transcode(
    session: Annotated[Path, typer.Argument(help="The session file.", show_default=False)],
    camera: Annotated[list[str] | None, typer.Option("--camera", show_default=False,
                                                        help="Camera to transcode (repeat; default: "
                                                             "every camera with stored frames).")] = None,
    codec: Annotated[Codec, typer.Option("--codec", help="ffv1, magicyuv: lossless (.mkv); x264: lossy, "
                                         "for viewing (.mp4).")] = Codec.ffv1,
    out_dir: Annotated[Path | None, typer.Option("--out-dir", show_default=False,
                                                    help="Folder of the videos (default: the session's).")
                       ] = None,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace existing videos and the cameras' "
                                            "video records.")] = False,
    verify: Annotated[bool, typer.Option("--verify/--no-verify", help="Decode every frame of each video and "
                                         "compare it with the stored frames (pixel-exact when lossless).")
                      ] = True,
) -> None:
    """Encode the stored frames of a session's cameras into <session>.<camera>.<codec>.mkv|mp4
    files (written under a temporary name, verified, then renamed) and record video_file,
    video_sha256, codec and video_frames on each camera group; the raw frames are kept as they are."""
    from acq.transcode import transcode_session

    err = consoles.stderr()
    with Progress(TextColumn("{task.description}"), BarColumn(bar_width=None), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=err, transient=True) as bar:
        task = bar.add_task("transcoding", total=None)

        def progress(cam: str, done: int, total: int, stage: str) -> None:
            bar.update(task, description=f"{cam}: {stage}", completed=done, total=total)

        results = transcode_session(session, cameras=camera, codec=codec.value, out_dir=out_dir,
                                    overwrite=overwrite, verify=verify, progress=progress)
    out = consoles.stdout()
    for r in results:
        check = "not verified"
        if r.verified:
            check = ("every frame identical" if r.mean_abs_error is None
                     else f"mean abs error {r.mean_abs_error:.2f} DN")
        out.print(f"{r.camera}: {r.path} ({r.frames} frames, {r.codec}, {check}, sha256 {r.sha256[:16]}...)",
                  markup=False, highlight=False, soft_wrap=True)
