"""Morphologies: the fast model on every built-in body, beside the paper replica (issue 12).

The figures of issue 12 ("Figures"), with the paper replica on the same data and budget.

Per robot (serial arms, the panda with its two prismatic fingers, the four-legged A1): a
dataset collected here with the paper's five cameras fitted to the robot's reach (seed 0;
reused and completed when present), the ``fast`` preset and the paper replica trained side by
side for the same budget on one core each, both scored on the same held-out test poses against
the TRUE mesh (:func:`selfmodel.query.evaluate.evaluate`: Chamfer-L1, IoU, mesh time and the
figures without a meshing floor), the exact oracle meshed the same way on those poses (the
floor of Chamfer-L1 at that resolution, measured in the same run), and the fast model's
learned kinematic tree scored against the URDF's (:meth:`OracleSelfModel.structure`,
:func:`structure_errors`; the model never sees the URDF).

    python benchmarks/bench_morphologies.py                           # all robots, 15 min each
    python benchmarks/bench_morphologies.py --robots panda_hand a1    # some of them
    python benchmarks/bench_morphologies.py --no-paper --minutes 5    # fast only, another budget
    python benchmarks/bench_morphologies.py --render-only             # the section from the stored json
    python benchmarks/run.py --only morphologies                      # all robots, defaults

Results go to ``benchmarks/results/morphologies.json``, one entry per robot, written as soon as
that robot is done (an interrupted run keeps the robots it finished; a run of some robots keeps
the others); BENCHMARKS.md is re-rendered from it. Datasets and finished trainings in the
scratch folder are reused (``--retrain`` trains again).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import asdict, dataclass, replace
from pathlib import Path

HERE = Path(__file__).resolve().parent
ROOT = HERE.parent
ROBOTS = ("wx200", "kuka_iiwa", "xarm6", "panda_hand", "a1")
RESULTS = HERE / "results" / "morphologies.json"
SEED = 0
"""Seed of every dataset of this stage (a dataset found in the scratch folder must have it)."""

# issue 12's targets, on every robot
TARGETS = {"types_right": 1.0, "parents_right": 1.0, "axis_deg": 1.0, "accuracy_mm": 2.0, "surface_abs_sdf_mm": 1.5,
           "queries_per_s": 2e6, "mesh_s": 1.0}


@dataclass(frozen=True)
class Settings:
    """What the stage measures, and how much of it."""

    robots: tuple[str, ...] = ROBOTS
    """Built-in robots to measure, in this order."""
    poses: int = 2000
    """Poses per dataset."""
    minutes: float = 15.0
    """Training budget of each preset, minutes (one core each)."""
    paper: bool = True
    """Also train and score the paper replica on the same data and budget."""
    eval_poses: int = 10
    """Held-out test poses scored per robot (the same for both presets and the oracle)."""
    resolution: int = 256
    """Marching-cubes samples along the longest side of the bounds (beliefs and oracle alike)."""
    retrain: bool = False
    """Train again even where a finished run with the same budget is in the scratch folder."""
    quick: bool = False
    """A short version (labelled so): see :data:`QUICK`."""

    def check(self) -> None:
        from selfmodel.robots import BUILTIN_NAMES

        for r in self.robots:
            if r not in BUILTIN_NAMES:
                raise ValueError(f"unknown robot {r!r}; built-in robots: {', '.join(BUILTIN_NAMES)}")
        if len(set(self.robots)) != len(self.robots) or not self.robots:
            raise ValueError("name each robot once, at least one")
        for name in ("poses", "eval_poses", "resolution"):
            v = getattr(self, name)
            if isinstance(v, bool) or not isinstance(v, int) or v < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be a positive integer; got {v!r}")
        if not (math.isfinite(self.minutes) and self.minutes > 0):
            raise ValueError(f"--minutes must be positive; got {self.minutes!r}")


QUICK = dict(poses=300, minutes=1.0, eval_poses=2, resolution=128, quick=True)
"""The short version: 300 poses, 1 minute of training, 2 test poses at 128^3."""


# ----------------------------------------------------------------------------------------
def _train_one(data: str, out: str, preset: str, minutes: float, err_file: str) -> None:
    """Train one preset (in its own process, one thread); a failure leaves its message in ``err_file``."""
    from selfmodel.train import preset_config, train

    try:
        cfg = preset_config(preset, minutes=minutes, threads=1)
        train(data, out, cfg, overwrite=Path(out).exists(), progress=False)
    except Exception as e:  # the stage records why, and goes on with the next robot
        Path(err_file).write_text(f"{type(e).__name__}: {e}")
        raise


def _finished(run: Path, preset: str, minutes: float) -> bool:
    """A run of this stage that already trained ``preset`` for the budget."""
    f = run / "run.json"
    if not f.exists():
        return False
    try:
        rec = json.loads(f.read_text())
    except (OSError, ValueError):
        return False
    from selfmodel.errors import SelfModelError
    from selfmodel.train import train_config_from_dict

    try:
        tc = train_config_from_dict(rec.get("train_config", {}))
    except SelfModelError:
        return False
    return rec.get("preset") == preset and bool(rec.get("status", {}).get("done")) and tc.minutes == minutes \
        and tc.steps is None


def _dataset(name: str, st: Settings, work: Path) -> tuple[Path, float]:
    from selfmodel.data.collect_job import collect_dataset, rig_for
    from selfmodel.data.format import MANIFEST
    from selfmodel.robots import load_robot

    d = work / f"morph-{name}-{st.poses}"
    robot = load_robot(name)
    t = time.perf_counter()
    try:
        collect_dataset(d, robot, st.poses, rig=rig_for(robot), workers=2, seed=SEED,
                        resume=(d / MANIFEST).exists(), progress=True)
    finally:
        robot.close()
    return d, time.perf_counter() - t


def _train(name: str, data: Path, st: Settings, work: Path) -> tuple[dict[str, Path], dict[str, str], float]:
    """Train the presets not yet trained, side by side (one process and one core each)."""
    from _procs import run_side_by_side

    presets = ("fast", "paper") if st.paper else ("fast",)
    outs = {p: work / f"morph-{name}-{st.poses}-{p}" for p in presets}
    errors: dict[str, str] = {}
    todo = [p for p in presets if st.retrain or not _finished(outs[p], p, st.minutes)]
    t = time.perf_counter()
    err_files = {p: work / f".morph-{name}-{st.poses}-{p}.error" for p in todo}
    for f in err_files.values():
        f.unlink(missing_ok=True)
    codes = run_side_by_side([(_train_one, (str(data), str(outs[p]), p, st.minutes, str(err_files[p]))) for p in todo])
    for p, code in zip(todo, codes):
        if code != 0:
            f = err_files[p]
            errors[p] = f.read_text() if f.exists() else f"training stopped (exit code {code})"
            f.unlink(missing_ok=True)
    return outs, errors, (time.perf_counter() - t if todo else 0.0)


def _preset_result(run: Path, data: Path, st: Settings) -> dict:
    from bench_learn import _query_rate, one_thread
    from selfmodel.query.evaluate import EvalConfig, evaluate
    from selfmodel.query.learned import LearnedSelfModel
    from selfmodel.train.evidence import GAP_KIND_CURRENT
    from selfmodel.train.loop import rebuild_evidence

    one_thread()
    bound = json.loads((run / "run.json").read_text()).get("bound")
    if bound is not None and bound.get("gap") != GAP_KIND_CURRENT:
        rebuild_evidence(run, data=data)  # a run whose bound was made by an earlier version
    ev = evaluate(run, data, EvalConfig(poses=st.eval_poses, resolution=st.resolution), progress=True)
    rec = json.loads((run / "run.json").read_text())
    model = LearnedSelfModel.load(run)
    return {
        "summary": ev["summary"], "poses": ev["poses"], "train_status": rec["status"],
        "chain_init_s": (rec.get("chain_init") or {}).get("seconds"),
        "params": sum(p.numel() for p in model.net.parameters()),
        "weights_bytes": (run / "weights.safetensors").stat().st_size,
        "queries_per_s": _query_rate(model),
    }


def _structure(run: Path, oracle) -> dict:
    """The fast run's learned tree against the URDF's."""
    from selfmodel.errors import SelfModelError
    from selfmodel.query.evaluate import structure_errors
    from selfmodel.query.learned import LearnedSelfModel

    try:
        learned = LearnedSelfModel.load(run).structure()
        return {"learned": learned.to_dict(), **structure_errors(learned, oracle.structure())}
    except SelfModelError as e:
        return {"error": str(e)}


def _oracle_floor(oracle, ds, poses: list[int], st: Settings) -> dict:
    """The exact oracle meshed like the beliefs, against the true mesh, on the same poses; and
    its own figures on the surface metrics (see :func:`selfmodel.query.evaluate.oracle_reference`)."""
    from selfmodel.query.evaluate import EvalConfig, oracle_reference

    return oracle_reference(ds, poses, st.resolution, EvalConfig().chamfer_samples)


def measure_robot(name: str, st: Settings, work: Path) -> dict:
    """Every figure of one robot (see the module docstring)."""
    from run import machine
    from selfmodel.data import Dataset
    from selfmodel.errors import SelfModelError
    from selfmodel.query.oracle import OracleSelfModel

    t0 = time.time()
    data, collect_s = _dataset(name, st, work)
    outs, errors, train_wall = _train(name, data, st, work)
    ds = Dataset(data)
    res = {"robot": name, "dof": ds.robot.dof, "joint_types": list(ds.robot.joint_types), "dataset": str(data),
           "poses": st.poses, "seed": SEED, "collect_s": collect_s, "minutes": st.minutes, "eval_poses": st.eval_poses,
           "resolution": st.resolution, "paper": st.paper, "train_wall_s": train_wall, "presets": {}}
    for preset, run in outs.items():
        if preset in errors:
            res["presets"][preset] = {"error": errors[preset]}
            continue
        try:
            res["presets"][preset] = _preset_result(run, data, st)
        except SelfModelError as e:
            res["presets"][preset] = {"error": str(e)}
    oracle = OracleSelfModel(ds.robot)
    fast = res["presets"]["fast"]
    res["structure"] = {"error": "no trained fast model"} if "error" in fast else _structure(outs["fast"], oracle)
    if "poses" in fast:
        poses = fast["poses"]
    else:  # the test poses the runs would have used
        poses = [int(i) for i in json.loads((outs["fast"] / "run.json").read_text())["split"]["test"][: st.eval_poses]] \
            if (outs["fast"] / "run.json").exists() else list(range(st.eval_poses))
    res["oracle"] = _oracle_floor(oracle, ds, poses, st)
    res["measured"] = {**machine(), "quick": st.quick, "seconds": round(time.time() - t0, 1)}
    return res


# ----------------------------------------------------------------------------------------
def load_results(path: Path) -> dict:
    """The stored results ({} when there are none); a malformed file raises ValueError."""
    if not path.exists():
        return {}
    try:
        res = json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ValueError(f"{path} is unreadable: {e}") from None
    if not isinstance(res, dict) or ("robots" not in res and "skipped" not in res) \
            or not isinstance(res.get("robots", {}), dict):
        raise ValueError(f"{path} is not a result of this stage")
    return res


def _write(path: Path, res: dict) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    tmp.write_text(json.dumps(res, indent=2))
    os.replace(tmp, path)


def measure(st: Settings, work: Path, results: Path = RESULTS) -> dict:
    """Measure the robots of ``st``, storing each in ``results`` as soon as it is done; returns
    the stored results (with the robots measured before)."""
    st.check()
    old = load_results(results)
    kept = old.get("robots", {})
    if st.quick:
        full = [r for r in st.robots if r in kept and not kept[r].get("measured", {}).get("quick", True)]
        if full:
            raise ValueError(f"a quick run would replace the full measurement of {', '.join(full)} in {results}: "
                             "pass --results OTHER.json to keep it apart")
    work.mkdir(parents=True, exist_ok=True)
    for name in st.robots:
        print(f"[morphologies] {name}", flush=True)
        entry = measure_robot(name, st, work)
        kept = {**load_results(results).get("robots", {}), name: entry}
        order = [r for r in ROBOTS if r in kept] + [r for r in kept if r not in ROBOTS]
        stored = {"robots": {r: kept[r] for r in order}, "settings": asdict(st)}
        if "_meta" in old:
            stored["_meta"] = old["_meta"]
        _write(results, stored)
    return load_results(results)


def run(quick: bool, work: Path) -> dict:
    if quick:  # `make bench-quick` stays within its 10 minutes
        return {"skipped": "not measured by the quick benchmark; `make bench` or "
                           "`python benchmarks/bench_morphologies.py` measures it"}
    res = measure(Settings(), work)
    res.pop("_meta", None)  # run.py stamps this run's
    return res


# ----------------------------------------------------------------------------------------
def _get(d: dict | None, *keys):
    for k in keys:
        if not isinstance(d, dict) or k not in d or d[k] is None:
            return None
        d = d[k]
    return d


def _num(x, fmt: str, scale: float = 1.0) -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "—"
    return fmt.format(x * scale)


def render(r: dict) -> str:
    if "skipped" in r:
        return f"## Morphologies\n\n{r['skipped']}.\n"
    R = r["robots"]
    names = list(R)

    def S(n, preset, key):
        return _get(R[n], "presets", preset, "summary", key, "mean")

    def P(n, preset, key):
        return _get(R[n], "presets", preset, key)

    def ratio(a, b):
        return None if a is None or b is None or b == 0 else a / b

    def tot(n, key):
        return _get(R[n], "structure", "totals", key)

    def types(n):
        t = R[n]["joint_types"]
        pri = sum(k == "prismatic" for k in t)
        return f"{len(t)} DoF" + (f" ({len(t) - pri} revolute + {pri} prismatic)" if pri else "")

    rows = [
        ("Chamfer-L1, fast / exact oracle meshed the same way (ratio)",
         lambda n: _num(ratio(S(n, "fast", "chamfer_true"), _get(R[n], "oracle", "chamfer_true")), "{:.2f}"),
         "1 = the meshing floor"),
        ("Chamfer-L1, paper replica / fast (ratio)",
         lambda n: _num(ratio(S(n, "paper", "chamfer_true"), S(n, "fast", "chamfer_true")), "{:.1f}"),
         "Learn: >= 5 on wx200"),
        ("Chamfer-L1 to the true mesh, fast (mm)", lambda n: _num(S(n, "fast", "chamfer_true"), "{:.2f}", 1e3), "—"),
        ("Exact oracle meshed the same way: Chamfer-L1 (mm), the floor",
         lambda n: _num(_get(R[n], "oracle", "chamfer_true"), "{:.2f}", 1e3), "issue 12: 1.65 wx200, 2.3 panda, 4.4 kuka at 256^3"),
        ("Belief surface -> true mesh, mean (mm); the oracle's beside it",
         lambda n: f"{_num(S(n, 'fast', 'accuracy_true'), '{:.2f}', 1e3)} ({_num(_get(R[n], 'oracle', 'accuracy_true'), '{:.2f}', 1e3)})",
         f"<= {TARGETS['accuracy_mm']:g} mm"),
        ("Chamfer-L1 to the true body's outer surface, fast (oracle's) (mm)",
         lambda n: f"{_num(S(n, 'fast', 'chamfer_outer'), '{:.2f}', 1e3)} ({_num(_get(R[n], 'oracle', 'chamfer_outer'), '{:.2f}', 1e3)})",
         "faces inside the body left out; '—': measured before this figure existed, and the two rows below then "
         "count every link face (faces inside the body included)"),
        ("Mean |belief SDF| on the true surface above the floor (mm, no meshing); the oracle's",
         lambda n: f"{_num(S(n, 'fast', 'surface_abs_sdf'), '{:.2f}', 1e3)} ({_num(_get(R[n], 'oracle', 'surface_abs_sdf'), '{:.2f}', 1e3)})",
         f"<= {TARGETS['surface_abs_sdf_mm']:g} mm"),
        ("True surface above the floor > 5 mm from the belief; the oracle's",
         lambda n: f"{_num(S(n, 'fast', 'surface_far_share'), '{:.1f}%', 100)} ({_num(_get(R[n], 'oracle', 'surface_far_share'), '{:.1f}%', 100)})",
         "issue 10: <= 2% wx200, <= 5% kuka"),
        ("The same without the faces in slots narrower than ~7 mm (no camera looks in); the share in slots",
         lambda n: f"{_num(S(n, 'fast', 'open_far_share'), '{:.1f}%', 100)} ({_num(_get(R[n], 'oracle', 'slot_share'), '{:.1f}%', 100)})",
         "'—': measured before this split existed"),
        ("Mean |belief SDF| on the surface > 1 cm from the pose's cloud / within it (mm)",
         lambda n: f"{_num(S(n, 'fast', 'unseen_abs_sdf'), '{:.1f}', 1e3)} / {_num(S(n, 'fast', 'seen_abs_sdf'), '{:.1f}', 1e3)}",
         "issue 10: kuka unseen <= 6 mm"),
        ("Occupancy IoU", lambda n: _num(S(n, "fast", "iou"), "{:.3f}"), "oracle 1"),
        ("Error bound coverage within 5 cm of the true surface, all (seen / unseen surface)",
         lambda n: (f"{_num(S(n, 'fast', 'bound_coverage'), '{:.1f}%', 100)} ({_num(S(n, 'fast', 'bound_coverage_seen'), '{:.1f}%', 100)}"
                    f" / {_num(S(n, 'fast', 'bound_coverage_unseen'), '{:.1f}%', 100)})"), "issue 10: >= 95%"),
        ("Error bound coverage outside / inside the true body; true distance >= predicted - bound, outside",
         lambda n: (f"{_num(S(n, 'fast', 'bound_coverage_outside'), '{:.1f}%', 100)} / {_num(S(n, 'fast', 'bound_coverage_inside'), '{:.1f}%', 100)}"
                    f"; {_num(S(n, 'fast', 'bound_safe_outside'), '{:.1f}%', 100)}"), "outside: what a planner asks about"),
        ("Mean bound, all / outside the true body (mm)",
         lambda n: f"{_num(S(n, 'fast', 'bound_mean'), '{:.1f}', 1e3)} / {_num(S(n, 'fast', 'bound_mean_outside'), '{:.1f}', 1e3)}", "—"),
        ("SDF queries per second (one pose, 200k uniform points)", lambda n: _num(P(n, "fast", "queries_per_s"), "{:.2f} M", 1e-6),
         f">= {TARGETS['queries_per_s'] / 1e6:g} M"),
        ("Belief mesh time per pose (s)", lambda n: _num(S(n, "fast", "mesh_seconds"), "{:.2f}"), f"<= {TARGETS['mesh_s']:g} s"),
        ("Joint types right", lambda n: _num(tot(n, "types_right"), "{:.0f}%", 100), "100%"),
        ("Parents right", lambda n: _num(tot(n, "parents_right"), "{:.0f}%", 100), "100%"),
        ("Axis angle to the URDF's, max / mean (deg)",
         lambda n: f"{_num(tot(n, 'axis_deg_max'), '{:.2f}')} / {_num(tot(n, 'axis_deg_mean'), '{:.2f}')}",
         f"<= {TARGETS['axis_deg']:g} deg"),
        ("True joint origin -> learned axis line, max / mean (mm, revolute)",
         lambda n: f"{_num(tot(n, 'line_mm_max'), '{:.1f}')} / {_num(tot(n, 'line_mm_mean'), '{:.1f}')}", "—"),
        ("Joints reported unobserved", lambda n: "—" if tot(n, "unobserved") is None else (", ".join(tot(n, "unobserved")) or "none"),
         "a joint nobody sees: reported, not guessed"),
        ("Paper replica: Chamfer-L1 to the true mesh (mm)", lambda n: _num(S(n, "paper", "chamfer_true"), "{:.1f}", 1e3), "—"),
        ("Paper replica: belief surface -> true mesh (mm)", lambda n: _num(S(n, "paper", "accuracy_true"), "{:.1f}", 1e3), "—"),
        ("Paper replica: mean |belief SDF| on the true surface (mm)",
         lambda n: _num(S(n, "paper", "surface_abs_sdf"), "{:.1f}", 1e3), "—"),
        ("Paper replica: IoU", lambda n: _num(S(n, "paper", "iou"), "{:.3f}"), "—"),
        ("Paper replica: queries per second", lambda n: _num(P(n, "paper", "queries_per_s"), "{:.3f} M", 1e-6), "—"),
        ("Paper replica: mesh time per pose (s)", lambda n: _num(S(n, "paper", "mesh_seconds"), "{:.1f}"), "paper: 2.4 s (GPU)"),
        ("Training steps in the budget, fast / paper",
         lambda n: f"{_num(_get(R[n], 'presets', 'fast', 'train_status', 'step'), '{:,.0f}')} / "
                   f"{_num(_get(R[n], 'presets', 'paper', 'train_status', 'step'), '{:,.0f}')}", "—"),
        ("Preparation before the budget, fast (s; chain estimate)",
         lambda n: f"{_num(_get(R[n], 'presets', 'fast', 'train_status', 'prep_seconds'), '{:.0f}')} "
                   f"({_num(P(n, 'fast', 'chain_init_s'), '{:.0f}')})", "—"),
        ("Data and budget: poses, minutes per preset, test poses, resolution",
         lambda n: f"{R[n]['poses']:,}, {R[n]['minutes']:g} min, {R[n]['eval_poses']}, {R[n]['resolution']}^3", "—"),
    ]
    lines = [
        "## Morphologies\n",
        "Every built-in body: serial arms, the panda with both fingers active (two prismatic joints on the hand), "
        "and pybullet_data's Unitree A1 held in the air (a tree: four legs from the base). Per robot: a dataset "
        "collected with the paper's five cameras fitted to its reach (seed 0), the fast preset and the paper replica "
        "trained on it for the same budget, side by side on one core each, both scored on the same held-out test "
        "poses against the TRUE mesh; the exact oracle meshed the same way on those poses gives the floor of "
        "Chamfer-L1. The learned tree is scored against the URDF's (the model never sees it): joint type, parent "
        "(by name), the angle between the axis lines and the distance from the true joint origin to the learned "
        "line. Targets are issue 12's, on every robot.\n",
        "| Figure | " + " | ".join(f"{n} ({types(n)})" for n in names) + " | Target / reference |",
        "|---|" + "---|" * len(names) + "---|",
    ]
    for title, f, ref in rows:
        esc = title.replace("|", "\\|")  # a bar inside a cell would split it
        lines.append(f"| {esc} | " + " | ".join(f(n) for n in names) + f" | {ref} |")
    lines.append("")
    notes = []
    for n in names:
        for preset in ("fast", "paper"):
            err = _get(R[n], "presets", preset, "error")
            if err:
                notes.append(f"{n}, {preset}: {err}")
        if not R[n].get("paper", True):
            notes.append(f"{n}: the paper replica was not run (--no-paper)")
        err = _get(R[n], "structure", "error")
        if err and "error" not in R[n]["presets"]["fast"]:
            notes.append(f"{n}, learned structure: {err}")
    if notes:
        lines += ["Not measured: " + "; ".join(notes) + ".", ""]
    for n in names:
        js = _get(R[n], "structure", "joints")
        if not js:
            continue
        lines += [
            f"{n}: the learned tree joint by joint (learned / URDF; parents by name).",
            "",
            "| joint | type | parent | axis angle (deg) | origin -> axis line (mm) | observed |",
            "|---|---|---|---|---|---|",
        ]
        for j in js:
            mark = lambda ok: "" if ok else " **wrong**"  # noqa: E731
            lines.append(
                f"| {j['name']} | {j['kind']} / {j['true_kind']}{mark(j['type_right'])} | "
                f"{j['parent'] or 'base'} / {j['true_parent'] or 'base'}{mark(j['parent_right'])} | "
                f"{j['axis_deg']:.2f} | {_num(j['line_mm'], '{:.1f}')} | {'yes' if j['observed'] else 'no'} |")
        lines.append("")
    lines.append("Measured: " + "; ".join(
        f"{n} {R[n]['measured']['date']}, commit {R[n]['measured']['commit']}, "
        f"{'quick' if R[n]['measured']['quick'] else 'full'}, {R[n]['measured']['seconds']:.0f} s" for n in names) + ".\n")
    return "\n".join(lines)


# ----------------------------------------------------------------------------------------
def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                                 epilog="\n".join(x for x in __doc__.splitlines() if x.startswith("    python")))
    d = Settings()
    ap.add_argument("--robots", nargs="+", default=list(d.robots), metavar="ROBOT",
                    help=f"built-in robots to measure (default: {' '.join(d.robots)})")
    ap.add_argument("--quick", action="store_true",
                    help="short version: 300 poses, 1 min of training, 2 test poses at 128^3 (flags below override it)")
    ap.add_argument("--minutes", type=float, default=None, help=f"training budget per preset, minutes (default {d.minutes:g})")
    ap.add_argument("--poses", type=int, default=None, help=f"poses per dataset (default {d.poses})")
    ap.add_argument("--eval-poses", type=int, default=None, help=f"held-out test poses scored (default {d.eval_poses})")
    ap.add_argument("--resolution", type=int, default=None, help=f"marching-cubes resolution (default {d.resolution})")
    ap.add_argument("--no-paper", action="store_true", help="do not train or score the paper replica")
    ap.add_argument("--retrain", action="store_true", help="train again even where a finished run is in the work folder")
    ap.add_argument("--work", default=str(ROOT / "bench-out"), help="scratch folder for datasets and runs")
    ap.add_argument("--results", default=str(RESULTS), help="the stage's JSON (default benchmarks/results/morphologies.json)")
    ap.add_argument("--out", default=str(ROOT / "BENCHMARKS.md"),
                    help="BENCHMARKS.md to re-render (only with the default --results)")
    ap.add_argument("--render-only", action="store_true", help="measure nothing: render the section from --results")
    a = ap.parse_args(argv)
    from selfmodel.errors import SelfModelError

    results = Path(a.results)
    try:
        if not a.render_only:
            st = Settings(**(QUICK if a.quick else {}))
            over = {k: v for k, v in (("minutes", a.minutes), ("poses", a.poses), ("eval_poses", a.eval_poses),
                                      ("resolution", a.resolution)) if v is not None}
            st = replace(st, robots=tuple(a.robots), paper=not a.no_paper, retrain=a.retrain, **over)
            t0 = time.time()
            res = measure(st, Path(a.work), results)
            from run import machine

            res["_meta"] = {**machine(), "quick": st.quick, "seconds": round(time.time() - t0, 1)}
            _write(results, res)
        res = load_results(results)
        if not res:
            raise ValueError(f"no results in {results}: measure first")
    except (ValueError, SelfModelError) as e:
        print(f"bench_morphologies: error: {e}", file=sys.stderr)
        return 2
    print(render(res))
    if results.resolve() == RESULTS.resolve() and "_meta" in res:
        from run import write_markdown

        write_markdown(Path(a.out))
        print(f"[morphologies] wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
