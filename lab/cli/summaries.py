"""Console renderings of workflow results, shared by the commands that print them."""

from __future__ import annotations

from typing import TYPE_CHECKING

from rich.console import Console

if TYPE_CHECKING:  # the workflows import torch; keep `lab --version` fast
    from lab.workflows.simulation import ConsistencyCheck, SimulationSummary


def _line(out: Console, text: str) -> None:
    out.print(text, markup=False, highlight=False)


def print_simulation(out: Console, s: SimulationSummary) -> None:
    """A few lines on what a simulation wrote."""
    seconds = s.frames / s.rate_hz
    behaviours = ", ".join(f"{name} {100 * f:.0f}%" for name, f in s.behaviour_fraction.items())
    _line(out, f"simulated session: {s.path}")
    _line(out, f"  recording  {s.frames} frames at {s.rate_hz:g} Hz ({seconds:.1f} s), "
               f"{len(s.cameras)} cameras ({', '.join(s.cameras)}), {s.markers} markers")
    _line(out, f"  animal     {s.species}, {s.weight_g:g} g; behaviour: {behaviours}")
    _line(out, f"  detections {s.observations} in the images, {100 * s.visible_fraction:.0f}% truly "
               f"visible, {100 * s.confident_fraction:.0f}% with confidence > 0.9, "
               f"{s.outliers} confident outliers")
    _line(out, f"  labels     {s.labels} points in {s.labelled_frames} frames")
    _line(out, f"  took       {s.wall_time_s:.1f} s")


def print_consistency(out: Console, c: ConsistencyCheck) -> None:
    """The self-check of a simulated session."""
    med, p95 = c.triangulation_error_mm
    _line(out, f"  check      triangulating confident detections: median {med:.1f} mm, p95 {p95:.1f} mm "
               f"from the true markers ({100 * c.triangulated_fraction:.0f}% of markers seen by >= 2 "
               f"cameras)")
    med, p95 = c.label_error_px
    _line(out, f"             labels vs truth through the stored calibration: median {med:.2f} px, "
               f"p95 {p95:.2f} px")
