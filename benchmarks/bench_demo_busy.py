"""Demo on a busy machine: `make demo` while another process keeps one core busy (issue 11, item 2).

The demo (``selfmodel demo``, :func:`selfmodel.demo.run_demo` with its defaults, what
``make demo`` runs) runs in a subprocess into a fresh folder while a busy loop in another
process (``python -c 'while True: pass'``) takes one core for the whole run. Recorded: the
wall time, the demo's own figures read from what it wrote (Chamfer-L1 of its evaluation, the
avoid plans proposed and collision-free, the touch results, the diagnosis, the recovery), the
time of each of its steps (from its narration), and whether its report lists anything missing.
The busy loop is stopped at the end, also on an error or Ctrl-C.

    python benchmarks/bench_demo_busy.py                 # measure (about 15-20 min)
    python benchmarks/bench_demo_busy.py --render-only   # the section from the stored json
    python benchmarks/run.py --only demo_busy
"""

from __future__ import annotations

import argparse
import html
import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
RESULTS = HERE / "results" / "demo_busy.json"
TARGETS = {"chamfer_mm": 3.0, "avoid_free": 9, "minutes": 20.0}
"""Issue 11's: <= 3 mm Chamfer-L1, collision-free avoid plans for >= 9 of 10 tasks, <= 20 min."""

HOG = "while True: pass"
DEMO = "import sys; from selfmodel.cli import main; sys.exit(main(sys.argv[1:]))"
STEP = re.compile(r"\[demo (\d+)/(\d+)\] (.*?)\s+\[(\d+):(\d\d) elapsed\]")
DONE = re.compile(r"\[demo\] done.*?\[(\d+):(\d\d) elapsed\]")


def _cpu_seconds(pid: int) -> float | None:
    """User + system CPU time of a running process (Linux /proc), None where unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def _stop(proc: subprocess.Popen | None, group: bool = False) -> None:
    """End a process this stage started (and, with ``group``, the processes it started)."""
    if proc is None or proc.poll() is not None:
        return
    try:
        if group:
            os.killpg(proc.pid, signal.SIGTERM)
        else:
            proc.terminate()
        proc.wait(timeout=10)
    except (ProcessLookupError, PermissionError):
        return
    except subprocess.TimeoutExpired:
        try:
            os.killpg(proc.pid, signal.SIGKILL) if group else proc.kill()
        except (ProcessLookupError, PermissionError):
            return
        proc.wait()


def _fresh_folder(work: Path) -> Path:
    work.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    for k in range(100):
        out = work / (f"demo-busy-{stamp}" + (f"-{k}" if k else ""))
        try:
            out.mkdir()
            out.rmdir()  # the demo makes it; a name nobody else holds
            return out
        except FileExistsError:
            continue
    raise RuntimeError(f"no fresh folder name under {work}")


def run_busy_demo(work: Path, demo_args: tuple[str, ...] = ()) -> dict:
    """Run the demo with one core taken by a busy loop; returns the wall time, the exit code,
    the busy loop's CPU share and the paths of the demo's folder and log."""
    out = _fresh_folder(work)
    log = out.with_name(out.name + ".log")
    hog = demo = None
    previous = signal.getsignal(signal.SIGTERM)

    def on_term(signum, frame):
        raise SystemExit(128 + signum)

    try:
        signal.signal(signal.SIGTERM, on_term)  # a `kill` of the stage still stops the busy loop
    except ValueError:  # not the main thread
        previous = None
    try:
        hog = subprocess.Popen([sys.executable, "-c", HOG], stdin=subprocess.DEVNULL, stdout=subprocess.DEVNULL)
        hog_cpu0 = _cpu_seconds(hog.pid)
        t0 = time.perf_counter()
        with open(log, "wb") as f:
            demo = subprocess.Popen([sys.executable, "-c", DEMO, "demo", "--out", str(out), *demo_args], cwd=ROOT,
                                    stdin=subprocess.DEVNULL, stdout=f, stderr=subprocess.STDOUT, start_new_session=True)
            rc = demo.wait()
        wall = time.perf_counter() - t0
        hog_cpu1 = _cpu_seconds(hog.pid)
        hog_alive = hog.poll() is None
    finally:
        _stop(demo, group=True)
        _stop(hog)
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)
    share = None if hog_cpu0 is None or hog_cpu1 is None else (hog_cpu1 - hog_cpu0) / wall
    return {"folder": str(out), "log": str(log), "demo_args": list(demo_args), "exit_code": rc, "wall_s": wall,
            "hog": {"command": f"python -c '{HOG}'", "cpu_share": share, "alive_to_the_end": hog_alive},
            "cpu_count": os.cpu_count()}


# ----------------------------------------------------------------------------------------
def _read(path: Path) -> dict | None:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return None


def _task(tasks: Path, kind: str) -> dict | None:
    found = sorted(tasks.glob(f"{kind}-n*-s0.json"), key=lambda p: p.stat().st_mtime)
    return _read(found[-1]) if found else None


def report_missing(report: Path) -> list[str] | None:
    """The lines of the report's "Not in this report" list ([] for "Nothing"; None: no report)."""
    try:
        page = report.read_text()
    except OSError:
        return None
    part = page.split("<h2>Not in this report</h2>", 1)
    if len(part) < 2:
        return None
    part = part[1].split("<p class=\"note\">", 1)[0]
    return [html.unescape(m) for m in re.findall(r"<li class='missing'>(.*?)</li>", part, flags=re.S)]


def summarize_demo(folder: Path, log: Path | None = None) -> dict:
    """The demo's figures, read from what it wrote into ``folder`` (and its narration in ``log``)."""
    from selfmodel.run import RunFolder

    run = RunFolder(folder / "run-fast")
    out: dict = {}
    ev = _read(run.eval_json)
    if ev:
        s = ev["summary"]
        out["eval"] = {"poses": len(ev["poses"]), **{k: s[k]["mean"] for k in (
            "chamfer_true", "accuracy_true", "surface_abs_sdf", "surface_far_share", "iou", "mesh_seconds") if k in s}}
    rec = _read(run.record)
    if rec:
        out["train"] = {"status": rec.get("status"), "minutes": (rec.get("train_config") or {}).get("minutes")}
    ta = _task(run.tasks, "touch-any")
    if ta:
        s = ta["summary"]
        out["touch_any"] = {"n": ta["n"], "error_m": s["ours"]["mean"], "within_5mm": s["within_5mm"], "touched": s["touched"]}
    te = _task(run.tasks, "touch-ee")
    if te:
        s = te["summary"]
        out["touch_ee"] = {"n": te["n"], **{k: {"error_m": s[k]["mean"], "within_5mm": s[k]["within_5mm"]}
                                            for k in ("0.8/0.2", "scratch") if k in s}}
    av = _task(run.tasks, "avoid")
    if av:
        out["avoid"] = {"n": av["n"], "rules": {rule: {k: R[k] for k in ("proposed", "collision_free", "statuses", "escaped_start")}
                                                for rule, R in av["rules"].items()}}
    out["skipped_stages"] = _read(run.skipped) or {}
    dg = _read(run.damage_diagnosis)
    if dg:
        d = dg["diagnosis"]
        out["diagnosis"] = {"kind": d.get("kind"), "summary": d.get("summary"), "joint": d.get("joint"),
                            "angle_deg": d.get("angle_deg"), "recorded": dg.get("recorded_damage")}
    ad = _read(run.damage / "adapted" / RunFolder.ADAPT)
    if ad:
        out["recovery"] = {"before_m": ad.get("before_m"), "after_m": ad.get("after_m"), "train_seconds": ad.get("train_seconds")}
    out["report_missing"] = report_missing(RunFolder(folder).report)
    if log is not None and log.exists():
        text = log.read_text(errors="replace")
        out["steps"] = [{"step": int(m[0]), "of": int(m[1]), "what": m[2], "started_s": int(m[3]) * 60 + int(m[4])}
                        for m in STEP.findall(text)]
        done = DONE.findall(text)
        out["done_s"] = int(done[-1][0]) * 60 + int(done[-1][1]) if done else None
        errors = [ln for ln in text.splitlines() if ln.startswith("selfmodel: error:") or "Traceback" in ln]
        out["errors"] = errors[-5:]
    return out


def measure(work: Path, demo_args: tuple[str, ...] = ()) -> dict:
    res = run_busy_demo(work, demo_args)
    res.update(summarize_demo(Path(res["folder"]), Path(res["log"])))
    return res


def run(quick: bool, work: Path) -> dict:
    if quick:  # `make bench-quick` stays within its 10 minutes
        return {"skipped": "not measured by the quick benchmark; `make bench` or "
                           "`python benchmarks/bench_demo_busy.py` measures it"}
    return measure(work)


# ----------------------------------------------------------------------------------------
def render(r: dict) -> str:
    if "skipped" in r:
        return f"## Demo on a busy machine\n\n{r['skipped']}.\n"
    ev, av, ta, te = r.get("eval") or {}, r.get("avoid") or {}, r.get("touch_any"), r.get("touch_ee") or {}
    hog = r["hog"]
    share = "unknown" if hog.get("cpu_share") is None else f"{hog['cpu_share'] * 100:.0f}% of a core"
    args = " ".join(r.get("demo_args") or [])
    lines = [
        "## Demo on a busy machine\n",
        f"`make demo` (`selfmodel demo{' ' + args if args else ''}`, into a fresh folder) on {r['cpu_count']} cores while "
        f"`{hog['command']}` in another process keeps one busy for the whole run (it took {share}). The demo's figures "
        "are read from the files it wrote; the targets are issue 11's.\n",
        "| Figure | Measured | Target (issue 11) |",
        "|---|---|---|",
        f"| Wall time of the whole demo | {r['wall_s'] / 60:.1f} min (exit code {r['exit_code']}) | <= {TARGETS['minutes']:g} min |",
    ]
    if ev:
        lines.append(f"| Chamfer-L1 to the true mesh ({ev['poses']} test poses, 256^3) | {ev['chamfer_true'] * 1e3:.2f} mm | "
                     f"<= {TARGETS['chamfer_mm']:g} mm |")
    else:
        lines.append(f"| Chamfer-L1 to the true mesh | not evaluated | <= {TARGETS['chamfer_mm']:g} mm |")
    for rule, R in (av.get("rules") or {}).items():
        what = "min SDF <= margin" if rule == "min" else "sum of SDF <= tau (the paper's)"
        esc = f"; {R['escaped_start']} started inside the margin and planned out of it" if R.get("escaped_start") else ""
        lines.append(f"| Avoid ({what}): proposed / collision-free of {av['n']} | {R['proposed']} / {R['collision_free']}{esc} | "
                     f">= {TARGETS['avoid_free']}/10 collision-free |")
    if not av:
        why = (r.get("skipped_stages") or {}).get("avoid", "no result file")
        lines.append(f"| Avoid | not run: {why} | >= {TARGETS['avoid_free']}/10 collision-free |")
    if ta:
        lines.append(f"| Touch-any: within 5 mm / predicted touched of {ta['n']}; mean error | {ta['within_5mm']} / {ta['touched']}; "
                     f"{ta['error_m'] * 1e3:.1f} mm | — |")
    for k, label in (("0.8/0.2", "Touch-ee, lambda 0.8/0.2"), ("scratch", "Touch-ee, scratch EE net")):
        if k in te:
            lines.append(f"| {label}: within 5 mm of {te['n']}; mean error | {te[k]['within_5mm']}; {te[k]['error_m'] * 1e3:.1f} mm | — |")
    dg = r.get("diagnosis")
    if dg:
        rec = dg.get("recorded") or {}
        truth = f"{rec.get('kind')} {rec.get('joint')} at {rec.get('angle_deg')} deg" if rec.get("joint") else str(rec.get("kind"))
        lines.append(f"| Diagnosis | {dg['summary']} | the case: {truth} |")
    rc = r.get("recovery")
    if rc and rc.get("after_m") is not None:
        lines.append(f"| Recovery: belief error on the changed robot, before / after | {rc['before_m'] * 1e3:.1f} / "
                     f"{rc['after_m'] * 1e3:.1f} mm ({rc['train_seconds']:.0f} s of training) | — |")
    miss = r.get("report_missing")
    listed = "no report written" if miss is None else ("nothing" if not miss else "; ".join(miss))
    lines.append(f"| The report's \"Not in this report\" | {listed} | every refused or skipped stage listed |")
    st = (r.get("train") or {}).get("status") or {}
    if st:
        lines.append(f"| Training steps in its {r['train'].get('minutes') or '?'} min; preparation before | {st.get('step', 0):,}; "
                     f"{st.get('prep_seconds', 0):.0f} s | — |")
    if "mesh_seconds" in ev:
        lines.append(f"| Belief mesh time per pose | {ev['mesh_seconds']:.2f} s | — |")
    lines.append("")
    steps = r.get("steps") or []
    if steps:
        ends = [s["started_s"] for s in steps[1:]] + [r.get("done_s")]
        lines.append("Time of each step (from the demo's narration): " + "; ".join(
            f"{s['step']}/{s['of']} {s['what'].split(' (')[0][:60]}: "
            + (f"{(e - s['started_s']) / 60:.1f} min" if e is not None else "did not finish")
            for s, e in zip(steps, ends)) + ".")
        lines.append("")
    if r.get("errors"):
        lines += ["Errors in the demo's output: " + " / ".join(r["errors"]), ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(x for x in __doc__.splitlines() if x.startswith("    python")))
    ap.add_argument("--work", default=str(ROOT / "bench-out"), help="scratch folder (the demo's fresh folder goes in it)")
    ap.add_argument("--results", default=str(RESULTS), help="the stage's JSON (default benchmarks/results/demo_busy.json)")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"),
                    help="BENCHMARKS.md to re-render (only with the default --results)")
    ap.add_argument("--quick", action="store_true",
                    help="run `selfmodel demo --quick` instead (a smoke run, labelled quick; the targets are for the full demo)")
    ap.add_argument("--render-only", action="store_true", help="measure nothing: render the section from --results")
    a = ap.parse_args(argv)
    results = Path(a.results)
    if not a.render_only:
        from run import machine

        if a.quick and results.exists():
            try:
                old_quick = json.loads(results.read_text()).get("_meta", {}).get("quick", True)
            except (OSError, ValueError, AttributeError):
                old_quick = True
            if not old_quick:
                print(f"bench_demo_busy: error: a quick run would replace the full measurement in {results}: "
                      "pass --results OTHER.json to keep it apart", file=sys.stderr)
                return 2
        t0 = time.time()
        res = measure(Path(a.work), ("--quick",) if a.quick else ())
        res["_meta"] = {**machine(), "quick": a.quick, "seconds": round(time.time() - t0, 1)}
        results.parent.mkdir(parents=True, exist_ok=True)
        tmp = results.with_name(f".{results.name}.tmp")
        tmp.write_text(json.dumps(res, indent=2))
        os.replace(tmp, results)
    try:
        res = json.loads(results.read_text())
        text = render(res)
    except (OSError, ValueError, KeyError, TypeError) as e:
        print(f"bench_demo_busy: error: cannot render {results}: {e}", file=sys.stderr)
        return 2
    print(text)
    if results.resolve() == RESULTS.resolve():
        from run import write_markdown

        write_markdown(Path(a.out))
        print(f"[demo_busy] wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
