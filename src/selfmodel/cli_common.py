"""What the subcommand modules share (``cli``, ``cli_viz``, ``cli_real``, ...): joint angles
parsed from the command line and the tables they print. Imports nothing of the stages, so
every ``cli_*`` module can use it without importing ``cli``."""

from __future__ import annotations

import numpy as np

from .errors import SelfModelError


def parse_joints(text: str, dof: int, what: str, limits=None) -> np.ndarray:
    """Joint angles (dof,) from 'a,b,c'; ``limits`` = (names, lower_rad, upper_rad) refuses
    a value outside its joint's limits, naming the joint, the value and the limits."""
    try:
        q = np.array([float(x) for x in text.replace(",", " ").split()], dtype=np.float64)
    except ValueError:
        raise SelfModelError(f"{what} must be {dof} numbers (radians), e.g. '0.1,0.2,...'; got {text!r}") from None
    if len(q) != dof:
        raise SelfModelError(f"{what} needs {dof} joint values (radians); got {len(q)}")
    if not np.all(np.isfinite(q)):
        raise SelfModelError(f"{what} contains NaN or infinity")
    if limits is not None:
        names, lo, hi = limits
        for name, v, a, b in zip(names, q, np.asarray(lo, np.float64), np.asarray(hi, np.float64)):
            if not a - 1e-9 <= v <= b + 1e-9:
                raise SelfModelError(f"{what}: joint {name} = {v:.4f} rad is outside its limits [{a:.4f}, {b:.4f}] rad")
    return q


def print_table(rows: list[list[str]], header: list[str]) -> None:
    """Columns padded to their widest cell, two spaces apart."""
    widths = [max(len(str(x)) for x in col) for col in zip(header, *rows)]
    print("  ".join(h.ljust(w) for h, w in zip(header, widths)))
    for r in rows:
        print("  ".join(str(x).ljust(w) for x, w in zip(r, widths)))


def print_summary(s: dict) -> None:
    """A dataset's summary (:meth:`selfmodel.data.Dataset.summary`) as text."""
    print(f"dataset        {s['path']}")
    print(f"robot          {s['robot']} ({s['dof']} DoF: {', '.join(s['joints'])})")
    print(f"poses          {s['poses']}  (train {s['split']['train']}, val {s['split']['val']}, test {s['split']['test']})")
    print(f"points/pose    {s['points_per_pose']}  (mean distinct 2 mm voxels seen: {s['voxels_observed_mean']:.0f})")
    print(f"bounds (m)     min {s['bounds_m'][0]}  max {s['bounds_m'][1]}")
    print(f"source         {s['source']}{'  (sensor noise on)' if s['noise'] else ''}")
    print(f"on disk        {s['bytes_on_disk'] / 1e6:.1f} MB  ({s['bytes_per_pose'] / 1e3:.1f} kB per pose)")


__all__ = ["parse_joints", "print_summary", "print_table"]
