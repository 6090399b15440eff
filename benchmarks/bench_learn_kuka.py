"""Learn on kuka_iiwa (7 DoF): the fast model against the paper replica, as for the wx200."""

from __future__ import annotations

from pathlib import Path

from bench_learn import render_kuka, run_kuka


def run(quick: bool, work: Path) -> dict:
    if quick:  # `make bench-quick` stays within its 10 minutes
        return {"skipped": "not measured by the quick benchmark; `make bench` measures it"}
    return run_kuka(quick, work)


def render(r: dict) -> str:
    if "skipped" in r:
        return f"### kuka_iiwa (7 DoF)\n\n{r['skipped']}.\n"
    return render_kuka(r)
