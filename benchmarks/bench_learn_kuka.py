"""Learn on kuka_iiwa (7 DoF): the fast model against the paper replica, as for the wx200."""

from __future__ import annotations

from pathlib import Path

from bench_learn import render_kuka, run_kuka


def run(quick: bool, work: Path) -> dict:
    return run_kuka(quick, work)


def render(r: dict) -> str:
    return render_kuka(r)
