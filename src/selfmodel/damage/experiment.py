"""The paper's resiliency figure as data: ``selfmodel damage-experiment --run RUN``.

For each damage case (default: the paper's two, the elbow stuck at 90 deg and a stick on the
end effector), in simulation with the rig and robot of the run's (intact) dataset:

1. **detect**: ``observations`` poses of the damaged robot, collected with the intact
   dataset's seed (so their commands are those of intact poses the model saw): prediction
   errors now and on the intact observations with the same commands, and the gap;
2. **identify**: inferred vs commanded joint angles on those observations, and the diagnosis;
3. **recover**: ``train_observations`` new observations (another seed) and ``eval_poses``
   held-out poses (a third seed); fine-tuning for ``epochs`` epochs into a new run, with the
   Chamfer-L1 to the damaged robot's true shape every ``report_every`` epochs.

Everything is written under the output folder: the datasets, the adapted runs, and
``experiment.json`` / ``experiment.md``. The folders ``experiment.json`` names
(:data:`EXPERIMENT_PATH_FIELDS`, and each case's recovery's
:data:`~selfmodel.damage.recover.ADAPT_PATH_FIELDS`) are stored relative to its folder, so the
tree moved as a whole still reads (:func:`read_experiment`; files written before that hold
absolute paths, which read as they are).
"""

from __future__ import annotations

import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

from .._io import atomic_write_bytes, atomic_write_json, read_json_object
from ..collect.rig import RigConfig
from ..data import Dataset
from ..data.collect_job import collect_dataset
from ..data.format import MANIFEST
from ..errors import SelfModelError
from ..query.learned import LearnedSelfModel
from ..robots.damage import Damage
from ..run import RunFolder
from .diagnose import diagnose
from .recover import ADAPT_PATH_FIELDS, AdaptConfig, adapt, poses_for_train_count

DEFAULT_CASES = ("stuck:elbow:90", "stick:0.15:0.01")
#: The fields of ``experiment.json`` that name folders: the run and its intact dataset (each
#: case's ``recovery`` names its folders in :data:`~selfmodel.damage.recover.ADAPT_PATH_FIELDS`).
EXPERIMENT_PATH_FIELDS = ("run", "intact_data")


@dataclass(frozen=True)
class ExperimentConfig:
    """The resiliency experiment."""

    cases: tuple[str, ...] = DEFAULT_CASES
    """Damage cases (the --damage syntax of collect)."""
    observations: int = 5
    """Observations diagnosed per case."""
    train_observations: int = 50
    """New observations to adapt on (the paper: 50)."""
    epochs: int = 100
    """Adaptation epochs (the paper: 100)."""
    report_every: int = 10
    """Epochs between measurements (the paper: 10)."""
    eval_poses: int = 5
    """Held-out poses of the damaged robot measuring the belief."""
    resolution: int = 128
    """Marching-cubes resolution of the belief meshes."""
    workers: int = 1
    """Collection worker processes."""
    threads: int = 1
    """torch threads while training."""
    adapt: bool = True
    """Run the recovery step."""
    device: str = "cpu"
    """'cpu' or 'cuda': where the self-model computes and is adapted."""


def collect_case(intact_ds, damage, out: Path, poses: int, seed: int, workers: int = 1, progress: bool = False):
    """Observations of ``intact_ds``'s robot after ``damage`` with the same rig (reused when complete)."""
    if isinstance(damage, str):
        damage = Damage.parse(damage)
    if intact_ds.manifest.get("source", "sim") != "sim":
        raise SelfModelError(f"the damage experiment simulates the robot; {intact_ds.path} is a recording, not simulated data")
    out = Path(out)
    if (out / MANIFEST).exists():
        try:
            ds = Dataset(out)
            rec = ds.manifest
            if (len(ds) >= poses and rec.get("seed") == seed and rec.get("damage") == damage.resolved(intact_ds.robot).to_dict()
                    and rec.get("rig") == intact_ds.manifest["rig"]):
                return ds
        except SelfModelError:
            pass
    rig = RigConfig.from_dict(intact_ds.manifest["rig"])
    return collect_dataset(out, intact_ds.robot, poses, rig=rig, seed=seed, workers=workers, overwrite=out.exists(),
                           progress=progress, damage=damage, shard_size=25)


def case_slug(case: str) -> str:
    """A damage case ('stuck:elbow:90') as a folder name ('stuck_elbow_90')."""
    return "".join(c if c.isalnum() or c in "-." else "_" for c in case)


def run_experiment(run: str | Path, out: str | Path, cfg: ExperimentConfig = ExperimentConfig(), *,
                   progress: bool = True, log=print, data: str | Path | None = None) -> dict:
    """Run every case; returns the record also written to ``out/experiment.json``. The intact
    reference is the run's dataset (``data``: that dataset moved elsewhere)."""
    run, out = Path(run), Path(out)
    record = RunFolder(run).read()
    try:
        intact = Dataset(record.dataset_folder(data))
    except SelfModelError as e:
        raise SelfModelError(f"no intact reference: {e}") from None
    damages = [Damage.parse(c).resolved(intact.robot) for c in cfg.cases]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise SelfModelError(f"cannot create {out}: {e.strerror or e}") from None
    model = LearnedSelfModel.load(run, record=record).to(cfg.device)
    seed = int(intact.seed)
    result = {"run": str(run.resolve()), "intact_data": str(intact.path.resolve()), "config": asdict(cfg), "cases": []}
    for case, dmg in zip(cfg.cases, damages):
        t0 = time.perf_counter()
        slug = case_slug(case)
        log(f"[{case}] collecting {cfg.observations} observations of the damaged robot ({dmg.describe()})")
        obs_ds = collect_case(intact, dmg, out / slug / "observe", cfg.observations, seed, cfg.workers, progress)
        dg, drec = diagnose(model, obs_ds, intact, poses=cfg.observations, always_identify=True)
        log(f"[{case}] diagnosis: {dg.summary}")
        row = {"case": case, "damage": dmg.to_dict(), "diagnosis": drec["diagnosis"], "summary": dg.summary,
               "kind": dg.kind}
        if cfg.adapt:
            n_poses = poses_for_train_count(cfg.train_observations, seed + 1000)
            log(f"[{case}] collecting {n_poses} poses ({cfg.train_observations} to adapt on) and {cfg.eval_poses} evaluation poses")
            new_ds = collect_case(intact, dmg, out / slug / "adapt-data", n_poses, seed + 1000, cfg.workers, progress)
            ev_ds = collect_case(intact, dmg, out / slug / "eval-data", cfg.eval_poses, seed + 2000, cfg.workers, progress)
            acfg = AdaptConfig(epochs=cfg.epochs, report_every=cfg.report_every, eval_poses=cfg.eval_poses,
                               resolution=cfg.resolution, threads=cfg.threads, device=cfg.device)
            row["recovery"] = adapt(run, new_ds.path, out / slug / "run-adapted", acfg, eval_data=ev_ds.path,
                                    overwrite=True, progress=progress, log=lambda s: log(f"[{case}] {s}"))
        row["seconds"] = time.perf_counter() - t0
        result["cases"].append(row)
    atomic_write_json(out / RunFolder.DAMAGE_EXPERIMENT, _paths(result, RunFolder(out).relative_path))
    atomic_write_bytes(out / RunFolder.DAMAGE_EXPERIMENT_MD, experiment_text(result).encode())
    return result


def _paths(result: dict, convert) -> dict:
    """``result`` with ``convert`` applied to the folders it names (:data:`EXPERIMENT_PATH_FIELDS`
    and each case's recovery's :data:`~selfmodel.damage.recover.ADAPT_PATH_FIELDS`)."""
    def apply(d: dict, keys) -> dict:
        return {**d, **{k: str(convert(d[k])) for k in keys if isinstance(d.get(k), str) and d[k]}}

    out = apply(result, EXPERIMENT_PATH_FIELDS)
    cases = result.get("cases")
    if isinstance(cases, list):
        out["cases"] = [{**c, "recovery": apply(c["recovery"], ADAPT_PATH_FIELDS)}
                        if isinstance(c, dict) and isinstance(c.get("recovery"), dict) else c for c in cases]
    return out


def read_experiment(path: str | Path) -> dict:
    """An ``experiment.json`` (the file, or the folder holding it), the folders it names as
    absolute paths taken from where the file is now (absolute ones, of older files, as they are)."""
    p = Path(path)
    if p.is_dir():
        p = p / RunFolder.DAMAGE_EXPERIMENT
    return _paths(read_json_object(p), RunFolder(p.parent).resolve_path)


def experiment_text(result: dict) -> str:
    """The experiment as Markdown: one section per case (detect, identify, recover)."""
    lines = [f"# Damage experiment on `{result['run']}`", ""]
    for row in result["cases"]:
        d = row["diagnosis"]
        det = d["detection"]
        names = d["joint_names"]
        units = d.get("joint_units") or ["deg"] * len(names)  # mm for a prismatic joint
        lines += [f"## {row['case']}", "", f"Diagnosis: **{row['summary']}**", ""]
        lines += ["| obs | error now (mm) | intact, same commands (mm) | gap (mm) | "
                  + " | ".join(f"{n}: commanded -> inferred ({u})" for n, u in zip(names, units)) + " |",
                  "|---|---|---|---|" + "---|" * len(names)]
        for i, (e, r, g) in enumerate(zip(det["errors_m"], det["reference_m"], det["gaps_m"])):
            qc = d["commanded_deg"][i]
            qi = d["inferred_deg"][i] if d["inferred_deg"] else [math.nan] * len(names)
            paired = "" if det["paired"][i] else " (median)"
            lines.append(f"| {i} | {e * 1e3:.2f} | {r * 1e3:.2f}{paired} | {g * 1e3:.2f} | "
                         + " | ".join(f"{a:.1f} -> {b:.1f}" for a, b in zip(qc, qi)) + " |")
        lines.append("")
        rc = row.get("recovery")
        if rc:
            lines += [f"Recovery on {rc['observations']} new observations ({rc['steps_per_epoch']} steps an epoch): "
                      f"Chamfer-L1 to the damaged robot's true shape, {len(rc['eval_poses'])} held-out poses"
                      + (f"; the intact model on the intact robot: {rc['intact_m'] * 1e3:.2f} mm" if rc.get("intact_m") else ""),
                      "", "| epoch | training (s) | Chamfer-L1 (mm) | prediction error (mm) |", "|---|---|---|---|"]
            lines += [f"| {c['epoch']} | {c['train_seconds']:.1f} | {c['chamfer_mean_m'] * 1e3:.2f} | "
                      f"{c['prediction_error_m'] * 1e3:.2f} |" for c in rc["curve"]]
            lines.append("")
    return "\n".join(lines)


__all__ = ["DEFAULT_CASES", "EXPERIMENT_PATH_FIELDS", "ExperimentConfig", "collect_case", "experiment_text",
           "read_experiment", "run_experiment"]
