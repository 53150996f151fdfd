"""``lab simulate``: a simulated recording with ground truth, written as a session file."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from lab.cli import console as consoles
from lab.cli.summaries import print_simulation


def simulate(
    out: Annotated[Path, typer.Option("--out", "-o", help="Session file to write (.h5).")],
    rig: Annotated[Path, typer.Option("--rig", help="A rig file whose cameras are simulated.")] = Path(
        "rigs/sim-4cam.toml"),
    frames: Annotated[int, typer.Option("--frames", "-n", min=1, help="Number of frames.")] = 1000,
    seed: Annotated[int, typer.Option("--seed", min=0, help="Random seed; same seed, same session.")] = 0,
    labels: Annotated[int, typer.Option("--labels", min=0,
                                        help="Frames to label like a human would (evenly spread).")] = 200,
    label_noise: Annotated[str, typer.Option(
        "--label-noise", help="The simulated labeller: 'gaussian' (0.8 px) or 'realistic' (errors like real "
                              "manual labels: heavier tails and 1 % clicked on a wrong spot).")] = "gaussian",
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace an existing session file.")] = False,
) -> None:
    """Simulate a recording of a rodent on a simulated rig: cameras, triggers, 2D detections,
    manual-like labels and the ground truth (joints, angles, bone lengths, marker offsets)."""
    from detect.simulated import LabelNoise
    from lab.rig import load_rig
    from lab.workflows.simulation import SimulationSettings, simulate_session

    try:
        labeller = LabelNoise.named(label_noise)
    except ValueError as error:
        raise typer.BadParameter(str(error), param_hint="--label-noise") from None
    summary = simulate_session(load_rig(rig), out, SimulationSettings(frames=frames, seed=seed,
                                                                      labelled_frames=labels,
                                                                      label_noise=labeller),
                               overwrite=overwrite)
    print_simulation(consoles.stdout(), summary)
