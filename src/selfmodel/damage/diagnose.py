"""Detect and identify from datasets: what ``selfmodel diagnose`` runs.

The observations come from one dataset (the first ``poses`` poses, or chosen indices); the
intact reference from another, which must record no damage. Its held-out poses (val and test
split) calibrate the threshold (:mod:`selfmodel.damage.detect`); an intact pose with the same
commanded joints as an observation, when there is one, gives that observation's paired gap.
The damage a simulated dataset records is ground truth: it is reported beside the diagnosis
for checking and never used by it.
"""

from __future__ import annotations

import sys

import numpy as np
from tqdm import tqdm

from ..data import Dataset
from ..errors import SelfModelError
from ..query.base import SelfModel
from ..robots.damage import damage_of_manifest
from .detect import MIN_POINTS, DetectConfig, Observations, calibrate, detect, paired_reference
from .identify import Diagnosis, IdentifyConfig, identify


def check_model_data(model: SelfModel, ds: Dataset, what: str) -> None:
    """``ds`` must be of the model's robot, joints, scene bounds and joint limits, with enough points."""
    name = model.robot_spec.name
    if name != ds.robot_spec.name or tuple(model.joint_names) != tuple(ds.joint_names):
        raise SelfModelError(
            f"{what} {ds.path} is of robot {ds.robot_spec.name!r} ({', '.join(ds.joint_names)}); "
            f"the model is of {name!r} ({', '.join(model.joint_names)})"
        )
    norm = ds.normalizer
    same = all(np.allclose(a, b, rtol=0.0, atol=1e-9) for a, b in zip(
        (*model.bounds_m, *model.joint_limits_rad), (norm.bounds_min_m, norm.bounds_max_m, norm.q_lower_rad, norm.q_upper_rad)))
    if not same:
        raise SelfModelError(
            f"{what} {ds.path} has other scene bounds or joint limits than the model "
            f"(collect damaged robots with --damage: they keep the intact robot's bounds)"
        )
    if ds.points_per_pose < MIN_POINTS:
        raise SelfModelError(f"{what} {ds.path} has too few points per pose ({ds.points_per_pose}; at least {MIN_POINTS})")


def check_intact(ds) -> None:
    """Refuse a dataset that records a damage as the intact reference."""
    d = damage_of_manifest(ds.manifest)
    if not d.is_intact:
        raise SelfModelError(
            f"the intact reference {ds.path} records a damage ({d.describe()}): pass observations of the intact robot"
        )


def reference_indices(ds, cfg: DetectConfig) -> list[int]:
    """Intact poses to calibrate on: the held-out (val, test) poses first, then the others."""
    sp = ds.split
    idx = [int(i) for i in list(sp["val"]) + list(sp["test"])]
    if len(idx) < cfg.max_reference:
        idx += [i for i in range(len(ds)) if i not in set(idx)][: cfg.max_reference - len(idx)]
    return sorted(idx[: cfg.max_reference])


def diagnose(
    model: SelfModel,
    data,
    intact,
    *,
    poses: int = 5,
    indices=None,
    detect_cfg: DetectConfig = DetectConfig(),
    identify_cfg: IdentifyConfig = IdentifyConfig(),
    always_identify: bool = False,
    progress: bool = False,
) -> tuple[Diagnosis, dict]:
    """Detect and identify a change from the observations in dataset ``data`` (a path or a
    :class:`selfmodel.Dataset`) against the intact dataset ``intact``.

    Returns the diagnosis and a JSON-ready record (the diagnosis, the datasets, and the
    damage ``data`` records, for checking). ``progress``: a bar of the four stages on stderr."""
    ds = data if isinstance(data, Dataset) else Dataset(data)
    ref_ds = intact if isinstance(intact, Dataset) else Dataset(intact)
    check_intact(ref_ds)
    check_model_data(model, ds, "the observations")
    check_model_data(model, ref_ds, "the intact reference")
    if indices is None:
        if poses < 1:
            raise SelfModelError(f"--poses must be at least 1; got {poses}")
        indices = list(range(min(int(poses), len(ds))))
    else:
        indices = [int(i) for i in indices]
        bad = [i for i in indices if not 0 <= i < len(ds)]
        if bad:
            raise SelfModelError(f"pose {bad[0]} is out of range for {ds.path} ({len(ds)} poses)")
    obs = Observations.from_dataset(ds, indices)
    ref = Observations.from_dataset(ref_ds, reference_indices(ref_ds, detect_cfg))
    # a bad input refused by a stage prints its one line, not a bar as well: the bar shows
    # (after a second) once a stage is done, naming the stage now running
    with tqdm(total=4, desc="diagnose", unit="stage", disable=not progress, file=sys.stderr, delay=1.0) as bar:

        def done(next_stage: str) -> None:
            bar.set_postfix_str(next_stage, refresh=False)
            bar.update()

        cal = calibrate(model, ref, detect_cfg)
        done("intact poses with the same commands")
        paired = paired_reference(model, obs, ref_ds, detect_cfg) if ref_ds.path.resolve() != ds.path.resolve() else None
        done("detect")
        det = detect(model, obs, cal, detect_cfg, paired)
        done("identify (joint search)")
        dg = identify(model, obs, det, cal, identify_cfg, run_search=True if always_identify else None)
        done("done")
    record = {
        "observations": str(ds.path),
        "intact_reference": str(ref_ds.path),
        "diagnosis": dg.to_dict(),
        "recorded_damage": damage_of_manifest(ds.manifest).to_dict(),
    }
    return dg, record


__all__ = ["check_intact", "check_model_data", "diagnose", "reference_indices"]
