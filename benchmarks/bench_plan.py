"""Plan: the paper's three planning tasks, three ways (fast, paper replica, oracle), on the same
seeded tasks, scored in ground truth (issue "Plan")."""

from __future__ import annotations

import time
import traceback
from pathlib import Path

SUBJECTS = ("fast", "paper", "oracle")
PAPER_TASKS = 20
"""The paper replica answers ~30x fewer SDF queries per second than `fast`: it runs the first
20 of the same seeded tasks (and only the 0.8/0.2 weighting of touch-EE) to keep `make bench`
within its time."""


def _find_run(work: Path, preset: str) -> Path | None:
    for cand in (work / "learn" / f"wx200-{preset}", work / f"learn-{preset}"):
        if (cand / "run.json").exists() and (cand / "weights.safetensors").exists():
            return cand
    return None


def run(quick: bool, work: Path) -> dict:
    import torch

    from selfmodel.errors import SelfModelError
    from selfmodel.tasks.ee_head import EEHeadConfig, train_ee_head
    from selfmodel.tasks.experiment import PAPER_SWEEP, load_subject, oracle_subject, run_avoid, run_touch_any, run_touch_ee

    torch.set_num_threads(1)
    n = 10 if quick else 100
    seed = 0
    sweep = ((0.8, 0.2),) if quick else PAPER_SWEEP
    res: dict = {"n": n, "seed": seed, "subjects": {}, "notes": []}
    for name in SUBJECTS:
        entry: dict = {}
        res["subjects"][name] = entry
        if name == "oracle":
            run_dir = None
        else:
            found = _find_run(work, name)
            if found is None:
                entry["skipped"] = (f"no trained {name} run under {work} (looked for learn/wx200-{name} and "
                                    f"learn-{name}); run the learn stage first")
                res["notes"].append(entry["skipped"])
                continue
            run_dir = found
            entry["run"] = str(found)
            try:
                cfg = EEHeadConfig(steps=1000 if quick else 3000)
                entry["ee_head"] = {"head": train_ee_head(found, False, cfg), "scratch": train_ee_head(found, True, cfg)}
            except SelfModelError as e:
                entry["ee_head"] = {"error": str(e)}
        subject = oracle_subject() if run_dir is None else load_subject(run_dir)  # a fast run baked (the default)
        entry["baked"] = bool(run_dir is not None and subject.model.baked)
        n_s = min(n, PAPER_TASKS) if name == "paper" else n
        entry["n"] = n_s
        for task, fn, kw in (
            ("touch_any", run_touch_any, {}),
            ("touch_ee", run_touch_ee, {"sweep": ((0.8, 0.2),) if name == "paper" else sweep}),
            ("avoid", run_avoid, {"planner": "rrtconnect"}),
            *((("avoid_rrtstar", run_avoid, {"planner": "rrtstar", "rules": ("min",)}),) if not quick and name != "paper" else ()),
        ):
            t0 = time.perf_counter()
            print(f"[bench plan] {name} {task} ({n_s} tasks)", flush=True)
            try:
                out = fn(subject, n_s, seed, **kw)
                for r in out.get("rules", {}).values():
                    secs = sorted(x["seconds"] for x in r.pop("rows", None) or [] if x.get("seconds") is not None)
                    if secs:  # the tail too (the stored result keeps summaries only)
                        r["seconds"]["p95"] = secs[min(len(secs) - 1, int(0.95 * len(secs)))]
                if task != "touch_ee":
                    out.pop("rows", None)
                else:
                    out["scatter"] = [{"x_m": r.get("target_to_train_ee_m"),
                                       "ours_m": r["methods"].get("0.8/0.2", {}).get("error_m"),
                                       "scratch_m": r["methods"].get("scratch", {}).get("error_m")} for r in out["rows"]]
                    out.pop("rows")
                entry[task] = out
            except SelfModelError as e:
                entry[task] = {"error": str(e)}
            except Exception as e:  # a benchmark keeps going; the traceback is kept for the record
                entry[task] = {"error": f"{type(e).__name__}: {e}", "traceback": traceback.format_exc()}
            entry.setdefault("seconds", {})[task] = time.perf_counter() - t0
    return res


def _m(s, scale=1e3, unit=" mm") -> str:
    if not s or s.get("mean") is None:
        return "—"
    return f"{s['mean'] * scale:.1f} +- {s['std'] * scale:.1f}{unit}"


def render(r: dict) -> str:
    from selfmodel.tasks.experiment import PAPER

    S = r["subjects"]
    names = [k for k in SUBJECTS if k in S]

    def cell(name, task, f):
        e = S[name]
        if "skipped" in e:
            return "skipped"
        t = e.get(task)
        if t is None:
            return "—"
        if "error" in t:
            return f"error: {t['error'][:80]}"
        try:
            return f(t)
        except (KeyError, TypeError):
            return "—"

    hdr = "| Figure | " + " | ".join(f"{k} (baked)" if S[k].get("baked") else k for k in names) + " | Paper | Target |"
    sep = "|---|" + "---|" * (len(names) + 2)
    counts = ", ".join(f"{k}: {S[k].get('n', r['n'])}" for k in names)
    lines = [f"## Plan (wx200, the same seeded tasks for every model, scored in the true geometry; tasks: {counts})\n"]
    for n_ in r.get("notes", []):
        lines.append(f"_Note: {n_}._\n")
    # EE head
    lines += ["EE head (two layers on the frozen kinematic features; paper: SIREN 128 -> 64 -> 3; fast: its part "
              "poses -> Linear 64 -> SiLU -> Linear 3), test EE error:\n", hdr, sep]

    def ee_cell(name, which):
        e = S[name]
        if name == "oracle":
            return "exact FK (0)"
        if "skipped" in e:
            return "skipped"
        h = e.get("ee_head", {})
        if "error" in h:
            return f"error: {h['error'][:60]}"
        e = h[which]["errors"]["test"]
        return _m({"mean": e["mean_m"], "std": e["std_m"]}, 100, " cm")

    lines.append("| Head on the pretrained branch | " + " | ".join(ee_cell(n_, "head") for n_ in names) + " | 0.5 cm | — |")
    lines.append("| Same net from scratch | " + " | ".join(ee_cell(n_, "scratch") for n_ in names) + " | 1.3 cm | — |")
    P = PAPER["any"]
    lines += ["", "Touch a 4 cm sphere with any part (true closest distance between the surfaces):\n", hdr, sep,
              "| Initial distance (home) | " + " | ".join(cell(n_, "touch_any", lambda t: _m(t["summary"]["initial"])) for n_ in names) + f" | {P['initial'][0] * 1e3:.1f} +- {P['initial'][1] * 1e3:.1f} mm | — |",
              "| Random trial | " + " | ".join(cell(n_, "touch_any", lambda t: _m(t["summary"]["random"])) for n_ in names) + f" | {P['random'][0] * 1e3:.1f} +- {P['random'][1] * 1e3:.1f} mm | — |",
              "| Visual self-model | " + " | ".join(cell(n_, "touch_any", lambda t: _m(t["summary"]["ours"])) for n_ in names) + f" | {P['ours'][0] * 1e3:.1f} +- {P['ours'][1] * 1e3:.1f} mm | fast <= 5 mm |",
              "| Seconds per task | " + " | ".join(cell(n_, "touch_any", lambda t: f"{t['summary']['seconds']['mean']:.2f}") for n_ in names) + f" | {P['seconds']} (GPU) | fast <= 1 s |",
              "| Within 5 mm | " + " | ".join(cell(n_, "touch_any", lambda t: f"{t['summary']['within_5mm']} / {t['n']}") for n_ in names) + " | — | — |"]
    P = PAPER["ee"]
    sweep_keys = []
    for n_ in names:
        t = S[n_].get("touch_ee") or {}
        for a, b in t.get("sweep", []):
            k = f"{a:g}/{b:g}"
            if k not in sweep_keys:
                sweep_keys.append(k)
    lines += ["", "Touch the sphere with the end effector (true distance from the EE point to the sphere's surface):\n", hdr, sep,
              "| Initial distance (home) | " + " | ".join(cell(n_, "touch_ee", lambda t: _m(t["summary"]["initial"])) for n_ in names) + f" | {P['initial'][0] * 1e3:.1f} +- {P['initial'][1] * 1e3:.1f} mm | — |",
              "| Random trial | " + " | ".join(cell(n_, "touch_ee", lambda t: _m(t["summary"]["random"])) for n_ in names) + f" | {P['random'][0] * 1e3:.1f} +- {P['random'][1] * 1e3:.1f} mm | — |",
              "| EE prediction (scratch net, lambda 1/0) | " + " | ".join(cell(n_, "touch_ee", lambda t: _m(t["summary"]["scratch"]) if "scratch" in t["summary"] else "—") for n_ in names) + f" | {P['scratch'][0] * 1e3:.1f} +- {P['scratch'][1] * 1e3:.1f} mm | — |"]
    for k in sweep_keys:
        a, b = (float(x) for x in k.split("/"))
        pk = f"{a:.1f}/{b:.1f}"
        pp = f"{P[pk][0] * 1e3:.1f} +- {P[pk][1] * 1e3:.1f} mm" if pk in P else "—"
        lines.append(f"| Visual self-model, lambda_EE/lambda_SDF {k} | " + " | ".join(
            cell(n_, "touch_ee", lambda t, k=k: _m(t["summary"][k]) + f", {t['summary'][k]['seconds']:.2f} s") for n_ in names)
            + f" | {pp}{', ' + str(P['seconds']) + ' s' if pk == '0.8/0.2' else ''} | {'fast <= 5 mm, <= 1 s' if pk == '0.8/0.2' else '—'} |")
    lines.append("| Generalization fits (error vs distance to nearest training EE) | " + " | ".join(
        cell(n_, "touch_ee", lambda t: "; ".join(f"{k}: {v['intercept_m'] * 1e3:.1f} mm + {v['slope']:.2f} x" for k, v in t["generalization_fits"].items()) or "—")
        for n_ in names) + " | Fig. 5C: pretrained flat, scratch rising | — |")
    P = PAPER["avoid"]
    lines += ["", "Touch with the EE while avoiding the 20 cm cube 40 cm above the base (OMPL; executed densely in PyBullet):\n", hdr, sep]
    for task, planner in (("avoid", "RRTConnect + simplify"), ("avoid_rrtstar", "RRT* + simplify")):
        for rule in ("min", "sum"):
            def f(t, rule=rule):
                R = t["rules"][rule]
                pct = f" ({100.0 * R['collision_free'] / R['proposed']:.1f}%)" if R["proposed"] else ""
                return (f"{R['proposed']}/{t['n']} proposed, {R['collision_free']}/{R['proposed']} free{pct}, "
                        f"EE {_m(R['ee_error'])}, {R['seconds']['mean']:.2f} s"
                        + (f" (median {R['seconds']['median']:.2f}, p95 {R['seconds']['p95']:.2f})" if "p95" in R["seconds"] else ""))
            if not any(rule in (S[n_].get(task) or {}).get("rules", {}) for n_ in names):
                continue
            c = next((S[n_][task]["rules"][rule]["checker"] for n_ in names if rule in (S[n_].get(task) or {}).get("rules", {})), {})
            desc = f"min SDF <= {c.get('margin_m', 0.02):.3f} m" if rule == "min" else "sum SDF <= tau (calibrated per model)"
            def g(n_, task=task, rule=rule, f=f):
                t = S[n_].get(task) or {}
                return cell(n_, task, f) if ("skipped" in S[n_] or "error" in t or rule in t.get("rules", {})) else "—"
            lines.append(f"| {planner}, {desc} | " + " | ".join(g(n_) for n_ in names)
                         + f" | {P['proposed']}/100, {P['collision_free']}/{P['proposed']} (96.84%), {P['seconds']} s | >= 99/100, 100% free, <= 2 s |")
    lines += ["", "Timings on this CPU with torch limited to one thread; the paper's on one RTX 2080 Ti GPU.", ""]
    return "\n".join(lines)
