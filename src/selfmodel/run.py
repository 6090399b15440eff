"""The run folder: every file a run holds, by name (:class:`RunFolder`), and its record
(``run.json``, read into a frozen :class:`RunRecord`).

    RUN/
      run.json                 the record: preset, model and training configs, normalizer, robot,
                               dataset path (relative to the run folder, and the absolute one it
                               had) and fingerprint, split, status (step, seconds, done)
      weights.safetensors      model weights (the latest checkpoint)
      checkpoint.safetensors   weights, optimizer moments, step and seconds: the resume point
                               (and the learned camera corrections, under calib.)
      evidence.safetensors     fast: where each part was seen, and the calibrated error bound
                               (``sdf(..., return_bound=True)``; :mod:`selfmodel.train.evidence`)
      baked.safetensors        fast: the part networks tabulated on grids (``LearnedSelfModel.bake``),
                               a cache keyed by the part weights (remade when they change)
      metrics.jsonl            one JSON object per logged step / validation
      snapshots/               weights-<seconds>s.safetensors, for learning curves
      eval.json, eval.md       ``selfmodel eval``
      ee_head.safetensors      ``selfmodel ee-head``: the head on the frozen kinematic features,
      ee_scratch.safetensors   the scratch baseline (``--scratch``),
      ee_head.json             and the reports of both
      tasks/                   ``selfmodel task`` results
      figures/                 ``selfmodel figures`` (and the report's figures)
      report.html              ``selfmodel report``
      renders/                 ``selfmodel render``
      interpolation/           ``selfmodel interpolate`` (step_XX.ply)
      adapt.json               in a run made by ``selfmodel adapt``: its recovery curve (the
                               folders it names relative to the run folder)
      skipped.json             {stage: reason} of the stages that were refused or skipped
                               (the demo notes them; the report lists them)
    RUN-damage/                beside the run: ``selfmodel damage-experiment`` (experiment.json, .md),
                               the demo's diagnosis (diagnosis.json) and recovered run (*/adapt.json)

This module names the files and reads and writes the record; the stages write their own
files (atomically, :mod:`selfmodel._io`). Paths a run's files store (the dataset, the run
``init_from`` names, the folders of ``adapt.json``) are relative to the run folder
(:meth:`RunFolder.relative_path`, read back by :meth:`RunFolder.resolve_path`; absolute ones of
older runs still read). Opening a run's model, robot and dataset is
:func:`selfmodel.query.open.open_run`.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar

from ._io import atomic_write_json, read_json_record
from .errors import SelfModelError
from .normalizer import Normalizer
from .robots import RobotSpec, spec_from_record

RUN_FORMAT = "selfmodel-run"
RUN_VERSION = 1
#: Fields every run.json holds.
REQUIRED_FIELDS = ("preset", "model_config", "normalizer", "robot", "split", "status")
SPLITS = ("train", "val", "test")
#: The stages that run on a trained run, in the demo's order (the keys of ``skipped.json``).
STAGES = ("eval", "ee-head", "ee-scratch", "touch-any", "touch-ee", "avoid", "diagnosis", "recovery")


@dataclass(frozen=True)
class RunFolder:
    """The paths of a run folder's files (none of them need exist)."""

    path: Path
    """The run folder."""

    RECORD: ClassVar[str] = "run.json"
    WEIGHTS: ClassVar[str] = "weights.safetensors"
    CHECKPOINT: ClassVar[str] = "checkpoint.safetensors"
    EVIDENCE: ClassVar[str] = "evidence.safetensors"
    BAKED: ClassVar[str] = "baked.safetensors"
    METRICS: ClassVar[str] = "metrics.jsonl"
    SNAPSHOTS: ClassVar[str] = "snapshots"
    EVAL_JSON: ClassVar[str] = "eval.json"
    EVAL_MD: ClassVar[str] = "eval.md"
    EE_HEAD: ClassVar[str] = "ee_head.safetensors"
    EE_SCRATCH: ClassVar[str] = "ee_scratch.safetensors"
    EE_REPORT: ClassVar[str] = "ee_head.json"
    TASKS: ClassVar[str] = "tasks"
    FIGURES: ClassVar[str] = "figures"
    REPORT: ClassVar[str] = "report.html"
    RENDERS: ClassVar[str] = "renders"
    INTERPOLATION: ClassVar[str] = "interpolation"
    ADAPT: ClassVar[str] = "adapt.json"
    SKIPPED: ClassVar[str] = "skipped.json"
    DAMAGE_SUFFIX: ClassVar[str] = "-damage"
    DAMAGE_EXPERIMENT: ClassVar[str] = "experiment.json"
    DAMAGE_EXPERIMENT_MD: ClassVar[str] = "experiment.md"
    DAMAGE_DIAGNOSIS: ClassVar[str] = "diagnosis.json"
    #: A ``selfmodel task`` result in ``tasks/`` (``.format(kind=, n=, seed=)``), and its Markdown.
    TASK_RESULT: ClassVar[str] = "{kind}-n{n}-s{seed}.json"
    TASK_RESULT_MD: ClassVar[str] = "{kind}-n{n}-s{seed}.md"
    #: A belief mesh of ``selfmodel interpolate`` in ``interpolation/`` (``.format(k=step)``).
    INTERPOLATION_STEP: ClassVar[str] = "step_{k:02d}.ply"

    def __post_init__(self) -> None:
        object.__setattr__(self, "path", Path(self.path))

    # ----- files -------------------------------------------------------------------------------
    @property
    def record(self) -> Path:
        return self.path / self.RECORD

    @property
    def weights(self) -> Path:
        return self.path / self.WEIGHTS

    @property
    def checkpoint(self) -> Path:
        return self.path / self.CHECKPOINT

    @property
    def evidence(self) -> Path:
        return self.path / self.EVIDENCE

    @property
    def baked(self) -> Path:
        return self.path / self.BAKED

    @property
    def metrics(self) -> Path:
        return self.path / self.METRICS

    @property
    def snapshots(self) -> Path:
        return self.path / self.SNAPSHOTS

    def snapshot(self, seconds: float) -> Path:
        """The snapshot of the weights after ``seconds`` of training."""
        return self.snapshots / f"weights-{int(round(seconds)):05d}s.safetensors"

    @property
    def eval_json(self) -> Path:
        return self.path / self.EVAL_JSON

    @property
    def eval_md(self) -> Path:
        return self.path / self.EVAL_MD

    @property
    def ee_head(self) -> Path:
        return self.path / self.EE_HEAD

    @property
    def ee_scratch(self) -> Path:
        return self.path / self.EE_SCRATCH

    def ee_file(self, scratch: bool) -> Path:
        """:attr:`ee_scratch` with ``scratch``, else :attr:`ee_head`."""
        return self.ee_scratch if scratch else self.ee_head

    @property
    def ee_report(self) -> Path:
        return self.path / self.EE_REPORT

    @property
    def tasks(self) -> Path:
        return self.path / self.TASKS

    @property
    def figures(self) -> Path:
        return self.path / self.FIGURES

    @property
    def report(self) -> Path:
        return self.path / self.REPORT

    @property
    def renders(self) -> Path:
        return self.path / self.RENDERS

    @property
    def interpolation(self) -> Path:
        return self.path / self.INTERPOLATION

    @property
    def adapt(self) -> Path:
        return self.path / self.ADAPT

    @property
    def damage(self) -> Path:
        """The sibling folder ``RUN-damage`` (damage experiments, the demo's diagnosis)."""
        return self.path.parent / f"{self.path.name}{self.DAMAGE_SUFFIX}"

    @property
    def damage_experiment(self) -> Path:
        """``RUN-damage/experiment.json``: the record of ``selfmodel damage-experiment``."""
        return self.damage / self.DAMAGE_EXPERIMENT

    @property
    def damage_experiment_md(self) -> Path:
        """``RUN-damage/experiment.md``: that record as Markdown."""
        return self.damage / self.DAMAGE_EXPERIMENT_MD

    @property
    def damage_diagnosis(self) -> Path:
        """``RUN-damage/diagnosis.json``: the demo's diagnosis of one damage case."""
        return self.damage / self.DAMAGE_DIAGNOSIS

    def adapted_runs(self) -> list[Path]:
        """Runs adapted from this one to a changed robot: ``RUN-damage/*/`` holding ``adapt.json``
        (the demo's recovered run)."""
        d = self.damage
        return sorted(p.parent for p in d.glob(f"*/{self.ADAPT}")) if d.is_dir() else []

    # ----- stages that were refused or skipped -------------------------------------------------
    @property
    def skipped(self) -> Path:
        """``skipped.json``: {stage: reason} of the stages on this run that were refused or
        skipped (keys of :data:`STAGES`), for the report."""
        return self.path / self.SKIPPED

    def read_skipped(self) -> dict[str, str]:
        """The refused or skipped stages and why ({} when none was noted)."""
        if not self.skipped.exists():
            return {}
        try:
            d = json.loads(self.skipped.read_text())
        except (OSError, ValueError) as e:
            raise SelfModelError(f"{self.skipped} is unreadable: {e}") from None
        if not isinstance(d, dict) or not all(isinstance(k, str) and isinstance(v, str) for k, v in d.items()):
            raise SelfModelError(f"{self.skipped} is malformed: expected an object of stage: reason")
        return d

    def note_skipped(self, stage: str, reason: str | None) -> None:
        """Note that ``stage`` (one of :data:`STAGES`) was refused or skipped and why; ``reason``
        None: it ran, the note is removed."""
        if stage not in STAGES:
            raise SelfModelError(f"unknown stage {stage!r}; stages: {', '.join(STAGES)}")
        try:
            d = self.read_skipped()
        except SelfModelError:
            d = {}
        if reason is None:
            if stage not in d:
                return
            d.pop(stage)
        else:
            d[stage] = str(reason)
        atomic_write_json(self.skipped, d)

    def owned(self) -> tuple[tuple[Path, ...], tuple[Path, ...]]:
        """(files, folders) of the run and of everything derived from its weights (EE heads,
        evaluations, task results, figures, the report): what ``train --overwrite`` removes.
        Files a user put into the folder are not among them."""
        files = (self.record, self.weights, self.checkpoint, self.evidence, self.baked, self.metrics, self.eval_json, self.eval_md,
                 self.ee_head, self.ee_report, self.ee_scratch, self.report, self.skipped)
        return files, (self.snapshots, self.tasks, self.figures, self.renders, self.interpolation)

    # ----- the record ----------------------------------------------------------------------------
    def exists(self) -> bool:
        """Whether the folder holds a run (its ``run.json``)."""
        return self.record.exists()

    def read_dict(self) -> dict:
        """``run.json`` as a dict, checked for the format tag and the required fields."""
        return read_json_record(self.path, self.RECORD, RUN_FORMAT, "run", REQUIRED_FIELDS)

    def read(self) -> RunRecord:
        """``run.json`` as a :class:`RunRecord`; a malformed record is one SelfModelError line."""
        return RunRecord.from_dict(self.read_dict(), self.path)

    def write(self, record: dict) -> None:
        """Replace ``run.json`` atomically."""
        atomic_write_json(self.record, record)

    def relative_path(self, target: str | Path) -> str:
        """``target`` as this folder's files store it: relative to the folder, with ``/`` (so a
        run and what it names, moved together or with the same relative layout, still find
        each other); absolute when no relative path exists (another drive). Read it back with
        :meth:`resolve_path`."""
        absolute = Path(target).resolve()
        try:
            return Path(os.path.relpath(absolute, self.path.resolve())).as_posix()
        except ValueError:
            return str(absolute)

    def resolve_path(self, stored: str | Path) -> Path:
        """A path stored by :meth:`relative_path`, taken from this folder; an absolute one (as
        runs stored before relative paths) as it is."""
        p = Path(stored)
        return p if p.is_absolute() else Path(os.path.normpath(self.path.resolve() / p))

    def dataset_location(self, dataset_dir: str | Path) -> dict:
        """Where the record keeps its dataset: ``path`` relative to this run folder
        (:meth:`relative_path`) and ``absolute_path``, where it was (the fallback when only the
        run folder moved). See :attr:`RunRecord.dataset_path`."""
        return {"path": self.relative_path(dataset_dir), "absolute_path": str(Path(dataset_dir).resolve())}

    def append_metrics(self, row: dict) -> None:
        """Append one row to ``metrics.jsonl``."""
        with open(self.metrics, "a") as f:
            f.write(json.dumps(row) + "\n")

    def __fspath__(self) -> str:
        return str(self.path)

    def __str__(self) -> str:
        return str(self.path)


@dataclass(frozen=True)
class RunStatus:
    """How far training got."""

    step: int
    """Optimizer steps taken."""
    seconds: float
    """Seconds of training spent."""
    done: bool
    """Whether the budget was used up (False: killed, or still running)."""


@dataclass(frozen=True)
class RunRecord:
    """A run's ``run.json``, validated and typed (see :meth:`RunFolder.read`)."""

    folder: Path
    """The run folder it was read from."""
    preset: str
    """'fast' or 'paper'."""
    model_config: dict = field(repr=False)
    """The network's settings (as :func:`selfmodel.model.registry.build_model` takes them)."""
    normalizer: Normalizer = field(repr=False)
    """World units <-> network units of the model (scene bounds, joint limits)."""
    robot: RobotSpec = field(repr=False)
    """The robot the run learned (built-in robots re-resolved on this machine)."""
    joint_names: tuple[str, ...]
    """Active joints, in the order of every joint vector."""
    split: dict[str, tuple[int, ...]] = field(repr=False)
    """Pose indices of the dataset: 'train', 'val', 'test'."""
    status: RunStatus
    """Training progress."""
    dataset_path: Path | None
    """Where the dataset it was trained on is (None: the record names none): the stored path
    taken relative to the run folder, else the stored ``absolute_path`` (records before
    relative paths hold only an absolute ``path``); of those that hold a dataset, the one whose
    ``dataset.json`` is the fingerprinted one, else the first. When neither holds one: the
    first, for the message; :meth:`dataset_folder` says it is missing."""
    raw: dict = field(repr=False)
    """The record as stored (train_config, dataset fingerprint, chain_init, ...)."""

    @classmethod
    def from_dict(cls, rec: dict, folder: str | Path) -> "RunRecord":
        folder = Path(folder)
        where = folder / RunFolder.RECORD

        def bad(what: str) -> SelfModelError:
            return SelfModelError(f"{where} is malformed: {what}")

        preset = rec["preset"]
        if not isinstance(preset, str) or not preset:
            raise bad(f"preset must be a name; got {preset!r}")
        if not isinstance(rec["model_config"], dict):
            raise bad("model_config is not an object")
        try:
            norm = Normalizer.from_dict(rec["normalizer"]) if isinstance(rec["normalizer"], dict) else None
            robot = spec_from_record(rec["robot"]) if isinstance(rec["robot"], dict) else None
        except SelfModelError as e:
            raise bad(str(e)) from None
        if norm is None or robot is None:
            raise bad("normalizer and robot must be objects")
        names = rec.get("joint_names") or list(robot.active_joints)
        if not isinstance(names, list) or not all(isinstance(n, str) for n in names) or len(names) != norm.dof:
            raise bad(f"joint_names must be {norm.dof} names (one per joint limit)")
        split = rec["split"]
        if not isinstance(split, dict) or any(k not in split for k in SPLITS):
            raise bad("split must hold train, val and test")
        typed_split: dict[str, tuple[int, ...]] = {}
        for k, v in split.items():
            if not isinstance(v, list) or not all(isinstance(i, int) and not isinstance(i, bool) and i >= 0 for i in v):
                raise bad(f"split {k!r} must be a list of pose indices")
            typed_split[str(k)] = tuple(v)
        st = rec["status"]
        try:
            status = RunStatus(step=int(st["step"]), seconds=float(st["seconds"]), done=bool(st.get("done", False)))
        except (KeyError, TypeError, ValueError, AttributeError):
            raise bad("status must hold step and seconds") from None
        if status.step < 0 or not math.isfinite(status.seconds):
            raise bad("status step and seconds must be non-negative numbers")
        ds = rec.get("dataset")
        if ds is not None and not (isinstance(ds, dict) and all(isinstance(ds.get(k, ""), str)
                                                                for k in ("path", "absolute_path", "manifest_sha256"))):
            raise bad("dataset must be an object with a path")
        dataset_path = _locate_dataset(folder, ds) if ds else None
        init_from = rec.get("init_from")
        if init_from is not None and not (isinstance(init_from, str) and init_from):
            raise bad(f"init_from must be the path of a run folder; got {init_from!r}")
        return cls(folder=folder, preset=preset, model_config=rec["model_config"], normalizer=norm, robot=robot,
                   joint_names=tuple(names), split=typed_split, status=status, dataset_path=dataset_path, raw=rec)

    @property
    def run(self) -> RunFolder:
        """The folder's files."""
        return RunFolder(self.folder)

    @property
    def init_from(self) -> Path | None:
        """The run whose weights started this one (``selfmodel adapt``), or None: stored
        relative to the run folder (older runs: absolute; :meth:`RunFolder.resolve_path`)."""
        stored = self.raw.get("init_from")
        return None if stored is None else self.run.resolve_path(stored)

    def get(self, key: str, default: Any = None) -> Any:
        """A field of the stored record this class does not type (``chain_init``, ``init_from``, ...)."""
        return self.raw.get(key, default)

    def dataset_folder(self, data: str | Path | None = None) -> Path:
        """The folder of the dataset the run was trained on: :attr:`dataset_path`, or ``data``
        (``--data``: the same dataset moved elsewhere). ``data`` must be that dataset: its
        ``dataset.json`` must have the sha256 the record fingerprinted at training (a dataset
        extended since then counts as another). Every problem is one SelfModelError line."""
        if data is None:
            if self.dataset_path is None:
                raise SelfModelError(f"the run {self.folder} does not name its dataset; pass --data DIR")
            if not (self.dataset_path / "dataset.json").is_file():
                raise SelfModelError(f"the dataset of run {self.folder} is not at {self.dataset_path} (moved or "
                                     "deleted?); pass --data DIR to say where it is now")
            return self.dataset_path
        data = Path(data)
        if not (data / "dataset.json").is_file():
            raise SelfModelError(f"no dataset at {data} (no {data / 'dataset.json'})")
        ds = self.raw.get("dataset") or {}
        want = ds.get("manifest_sha256")
        if want and _manifest_sha256(data) != want:
            trained = ", ".join(str(x) for x in (ds.get("robot"), ds.get("poses") and f"{ds['poses']} poses") if x)
            raise SelfModelError(f"{data} is not the dataset the run {self.folder} was trained on"
                                 f"{f' ({trained})' if trained else ''}: its dataset.json differs from the one "
                                 "fingerprinted in run.json")
        return data


def _manifest_sha256(dataset_dir: Path) -> str | None:
    """sha256 of a dataset's ``dataset.json`` (None when it cannot be read)."""
    try:
        return hashlib.sha256((Path(dataset_dir) / "dataset.json").read_bytes()).hexdigest()
    except OSError:
        return None


def _locate_dataset(folder: Path, entry: dict) -> Path | None:
    """:attr:`RunRecord.dataset_path` of a record's ``dataset`` entry (see there)."""
    places = []
    for p in (entry.get("path"), entry.get("absolute_path")):
        if p:
            place = RunFolder(folder).resolve_path(p)
            if place not in places:
                places.append(place)
    held = [p for p in places if (p / "dataset.json").is_file()]
    want = entry.get("manifest_sha256")
    for p in held:
        if want and _manifest_sha256(p) == want:
            return p
    return (held or places or [None])[0]


__all__ = ["REQUIRED_FIELDS", "RUN_FORMAT", "RUN_VERSION", "STAGES", "RunFolder", "RunRecord", "RunStatus"]
