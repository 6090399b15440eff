"""Run the benchmarks and write BENCHMARKS.md.

    python benchmarks/run.py [--quick] [--only collect ...] [--out BENCHMARKS.md]

Each stage has a module ``bench_<stage>.py`` with ``run(quick, work) -> dict`` (measure) and
``render(result) -> str`` (a Markdown section, every figure beside the paper's). Raw results
are kept in ``benchmarks/results/<stage>.json``; ``--only`` re-measures some stages and
re-renders the others from their stored results, so the file always shows one real run of
each stage with its date and machine.
"""

from __future__ import annotations

import argparse
import importlib
import json
import os
import platform
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
STAGES = ["collect", "learn", "learn_kuka", "noise", "plan", "plan_bound", "damage", "morphologies", "queries", "demo_busy"]


def machine() -> dict:
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    try:
        commit = subprocess.run(["git", "rev-parse", "--short", "HEAD"], cwd=ROOT, capture_output=True, text=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--untracked-files=no", "--", "src", "benchmarks",
                                ":(exclude)benchmarks/results"], cwd=ROOT,
                               capture_output=True, text=True).stdout.strip()
        if dirty:
            commit += " + uncommitted changes"
    except OSError:
        commit = "?"
    return {"cpu": cpu, "cores": os.cpu_count(), "python": platform.python_version(), "torch": torch.__version__,
            "commit": commit, "date": time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="short version (<= 10 min in all)")
    ap.add_argument("--only", nargs="*", default=None,
                    help=f"stages to measure (default: all of {STAGES}); `--only` alone re-renders the Markdown "
                         "from the stored results without measuring")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"))
    ap.add_argument("--work", default=str(ROOT / "bench-out"), help="scratch folder for datasets and runs")
    a = ap.parse_args()
    sys.path.insert(0, str(HERE))
    work = Path(a.work)
    work.mkdir(parents=True, exist_ok=True)
    todo = STAGES if a.only is None else a.only
    for s in todo:
        if s not in STAGES:
            print(f"run.py: error: unknown stage {s!r}; stages: {', '.join(STAGES)}", file=sys.stderr)
            return 2
    for s in todo:
        mod = importlib.import_module(f"bench_{s}")
        print(f"[bench] {s} ({'quick' if a.quick else 'full'})", flush=True)
        t0 = time.time()
        res = mod.run(quick=a.quick, work=work)
        res["_meta"] = {**machine(), "quick": a.quick, "seconds": round(time.time() - t0, 1)}
        write_result(s, res)
    write_markdown(Path(a.out))
    print(f"[bench] wrote {a.out}")
    return 0


def write_result(stage: str, res: dict) -> None:
    """Store a stage's raw result as ``results/<stage>.json`` (atomically)."""
    tmp = HERE / "results" / f".{stage}.json.tmp"
    tmp.write_text(json.dumps(res, indent=2))
    os.replace(tmp, HERE / "results" / f"{stage}.json")


def write_markdown(out: Path) -> None:
    """Render every stage's section from its stored result into ``out`` (BENCHMARKS.md)."""
    if str(HERE) not in sys.path:
        sys.path.insert(0, str(HERE))
    parts = [
        "# Benchmarks\n",
        "Measured by `make bench` (`make bench-quick` for the short version) on the machine named in each "
        "section. Every figure stands beside the paper's (Chen et al., Science Robotics 2022; their numbers "
        "come from a GPU workstation and a real or simulated WidowX 200). Raw results: `benchmarks/results/`.\n",
    ]
    for s in STAGES:
        f = HERE / "results" / f"{s}.json"
        if not f.exists():
            parts.append(f"## {s}\n\nNot measured yet.\n")
            continue
        res = json.loads(f.read_text())
        mod = importlib.import_module(f"bench_{s}")
        m = res["_meta"]
        parts.append(mod.render(res))
        parts.append(
            f"_Measured {m['date']} on {m['cpu']} ({m['cores']} cores), Python {m['python']}, torch {m['torch']}, "
            f"commit {m['commit']}, {'quick' if m['quick'] else 'full'} run, {m['seconds']} s._\n"
        )
    tmp = Path(out).with_suffix(".md.tmp")
    tmp.write_text("\n".join(parts))
    os.replace(tmp, out)


if __name__ == "__main__":
    sys.exit(main())
