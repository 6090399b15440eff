"""The run folder: every file a run holds, by name (:class:`RunFolder`), and its record
(``run.json``, read into a frozen :class:`RunRecord`).

    RUN/
      run.json                 the record: preset, model and training configs, normalizer, robot,
                               dataset path and fingerprint, split, status (step, seconds, done)
      weights.safetensors      model weights (the latest checkpoint)
      checkpoint.safetensors   weights, optimizer moments, step and seconds: the resume point
                               (and the learned camera corrections, under calib.)
      evidence.safetensors     fast: where each part was seen, and the calibrated error bound
                               (``sdf(..., return_bound=True)``; :mod:`selfmodel.train.evidence`)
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
      adapt.json               in a run made by ``selfmodel adapt``: its recovery curve
    RUN-damage/                beside the run: ``selfmodel damage-experiment``, the demo's
                               diagnosis and recovered run

This module names the files and reads and writes the record; the stages write their own
files (atomically, :mod:`selfmodel._io`). Opening a run's model, robot and dataset is
:func:`selfmodel.query.open.open_run`.
"""

from __future__ import annotations

import json
import math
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


@dataclass(frozen=True)
class RunFolder:
    """The paths of a run folder's files (none of them need exist)."""

    path: Path
    """The run folder."""

    RECORD: ClassVar[str] = "run.json"
    WEIGHTS: ClassVar[str] = "weights.safetensors"
    CHECKPOINT: ClassVar[str] = "checkpoint.safetensors"
    EVIDENCE: ClassVar[str] = "evidence.safetensors"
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
    ADAPT: ClassVar[str] = "adapt.json"
    DAMAGE_SUFFIX: ClassVar[str] = "-damage"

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
    def adapt(self) -> Path:
        return self.path / self.ADAPT

    @property
    def damage(self) -> Path:
        """The sibling folder ``RUN-damage`` (damage experiments, the demo's diagnosis)."""
        return self.path.parent / f"{self.path.name}{self.DAMAGE_SUFFIX}"

    def owned(self) -> tuple[tuple[Path, ...], tuple[Path, ...]]:
        """(files, folders) of the run and of everything derived from its weights (EE heads,
        evaluations, task results, figures, the report): what ``train --overwrite`` removes.
        Files a user put into the folder are not among them."""
        files = (self.record, self.weights, self.checkpoint, self.evidence, self.metrics, self.eval_json, self.eval_md,
                 self.ee_head, self.ee_report, self.ee_scratch, self.report)
        return files, (self.snapshots, self.tasks, self.figures)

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
    """The dataset it was trained on (None: the record names none)."""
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
        if ds is not None and not (isinstance(ds, dict) and isinstance(ds.get("path", ""), str)):
            raise bad("dataset must be an object with a path")
        path = ds.get("path") if ds else None
        dataset_path = None
        if path:
            dataset_path = Path(path) if Path(path).is_absolute() else folder / path
        return cls(folder=folder, preset=preset, model_config=rec["model_config"], normalizer=norm, robot=robot,
                   joint_names=tuple(names), split=typed_split, status=status, dataset_path=dataset_path, raw=rec)

    @property
    def run(self) -> RunFolder:
        """The folder's files."""
        return RunFolder(self.folder)

    def get(self, key: str, default: Any = None) -> Any:
        """A field of the stored record this class does not type (``chain_init``, ``init_from``, ...)."""
        return self.raw.get(key, default)


__all__ = ["REQUIRED_FIELDS", "RUN_FORMAT", "RUN_VERSION", "RunFolder", "RunRecord", "RunStatus"]
