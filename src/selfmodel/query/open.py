"""Open a run folder: its self-model, its robot and its dataset, read from one ``run.json``."""

from __future__ import annotations

from pathlib import Path
from typing import NamedTuple

from ..data import Dataset
from ..errors import SelfModelError
from ..robots import Robot, load_robot
from ..run import RunFolder, RunRecord
from .base import SelfModel
from .learned import LearnedSelfModel
from .oracle import DifferentiableOracle


class OpenedRun(NamedTuple):
    """What :func:`open_run` returns (unpacks as ``model, robot, dataset``)."""

    model: SelfModel
    """The run's :class:`LearnedSelfModel`, or with ``oracle=True`` the exact SDF of its robot."""
    robot: Robot | None
    """The true robot the run learned (close it when done); None only with ``robot_required=False``
    when it cannot be loaded (e.g. its URDF moved)."""
    dataset: Dataset | None
    """The dataset it was trained on; None when it cannot be opened (moved or deleted) and
    ``dataset_required`` is False."""


def open_run(run: str | Path | RunFolder, *, oracle: bool = False, device: str = "cpu", robot_required: bool = True,
             dataset_required: bool = False, data: str | Path | None = None) -> OpenedRun:
    """The self-model, the robot and the dataset of the run folder ``run``.

    Args:
        run: a run folder (one with ``run.json``).
        oracle: return the exact oracle of the run's robot (:class:`DifferentiableOracle`:
            differentiable w.r.t. the joints, so the touch tasks can descend on it) instead of
            the learned model.
        device: where the model computes.
        robot_required: a robot that cannot be loaded is an error (else: ``robot`` None; the
            oracle always needs it).
        dataset_required: a dataset that cannot be opened is an error (else: ``dataset`` None).
        data: the run's dataset at another place (``--data``, after a move); it must be the
            dataset the run was trained on (:meth:`RunRecord.dataset_folder`), and any
            problem with it is an error.

    Every problem (no run, a malformed run.json, weights that do not fit, a missing robot or
    dataset that is required) is one :class:`SelfModelError` line.
    """
    folder = run if isinstance(run, RunFolder) else RunFolder(run)
    record = folder.read()
    model: SelfModel = LearnedSelfModel.load(folder.path, device, record=record)
    robot = _robot(record, required=robot_required or oracle)
    try:
        dataset = run_dataset(record, data)
    except SelfModelError:
        if dataset_required or data is not None:
            if robot is not None:
                robot.close()
            raise
        dataset = None
    if oracle:
        model = DifferentiableOracle(robot).to(device)
    return OpenedRun(model, robot, dataset)


def run_dataset(record: RunRecord, data: str | Path | None = None) -> Dataset:
    """The dataset a run was trained on, where the record says or at ``data`` (the same dataset
    moved; :meth:`RunRecord.dataset_folder`); a SelfModelError line when it cannot be opened."""
    return Dataset(record.dataset_folder(data))


def _robot(record: RunRecord, required: bool) -> Robot | None:
    try:
        return load_robot(record.robot)
    except SelfModelError:
        if required:
            raise
        return None


__all__ = ["OpenedRun", "open_run", "run_dataset"]
