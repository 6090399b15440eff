"""Saving and loading a run's tensors: safetensors, atomic, pickle-free.

The run folder's files are named in :mod:`selfmodel.run` (``run.json``, ``weights.safetensors``,
``checkpoint.safetensors``: weights, optimizer moments, and in its metadata the step, the seconds
spent and the optimizer's settings, one file, so a kill at any moment leaves a consistent resume
point; ``metrics.jsonl``). Every file is replaced atomically; loading reads tensors with
safetensors and JSON, never pickle, so opening a run folder cannot execute code.
"""

from __future__ import annotations

import os
import tempfile
from pathlib import Path
from typing import Any

import torch

from ..errors import SelfModelError
from ..run import RUN_FORMAT, RUN_VERSION, RunFolder

CHECKPOINT = RunFolder.CHECKPOINT


def save_tensors(path: Path, tensors: dict[str, torch.Tensor], metadata: dict[str, str] | None = None) -> None:
    from safetensors.torch import save_file

    path = Path(path)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
    os.close(fd)
    try:
        save_file({k: v.detach().contiguous().cpu() for k, v in tensors.items()}, tmp, metadata=metadata)
        umask = os.umask(0)
        os.umask(umask)
        os.chmod(tmp, 0o666 & ~umask)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def load_tensors(path: Path) -> dict[str, torch.Tensor]:
    from safetensors import SafetensorError
    from safetensors.torch import load_file

    path = Path(path)
    if not path.exists():
        raise SelfModelError(f"missing weights file: {path}")
    try:
        return load_file(str(path))
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise SelfModelError(f"corrupted or unreadable weights file {path}: {e}") from None


def load_tensors_with_metadata(path: Path) -> tuple[dict[str, torch.Tensor], dict[str, str]]:
    from safetensors import SafetensorError, safe_open

    path = Path(path)
    try:
        with safe_open(str(path), framework="pt") as f:
            return {k: f.get_tensor(k) for k in f.keys()}, dict(f.metadata() or {})
    except (SafetensorError, OSError, ValueError, RuntimeError) as e:
        raise SelfModelError(f"corrupted or unreadable checkpoint {path}: {e}") from None


def optimizer_tensors(opt: torch.optim.Optimizer) -> tuple[dict[str, torch.Tensor], dict[str, Any]]:
    """Adam-like state as flat tensors plus JSON-able scalars."""
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if torch.is_tensor(v):
                tensors[f"{pid}.{k}"] = v
            else:
                scalars[f"{pid}.{k}"] = v
    return tensors, {"scalars": scalars, "param_groups": sd["param_groups"]}


def restore_optimizer(opt: torch.optim.Optimizer, tensors: dict[str, torch.Tensor], info: dict[str, Any]) -> None:
    state: dict[int, dict[str, Any]] = {}
    for key, v in tensors.items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    for key, v in info.get("scalars", {}).items():
        pid, k = key.split(".", 1)
        state.setdefault(int(pid), {})[k] = v
    opt.load_state_dict({"state": state, "param_groups": info["param_groups"]})


def read_run(run_dir: Path) -> dict:
    """``RUN/run.json`` as a dict (format and required fields checked); typed: :meth:`RunFolder.read`."""
    return RunFolder(run_dir).read_dict()


def write_run(run_dir: Path, record: dict) -> None:
    RunFolder(run_dir).write(record)


def append_metrics(run_dir: Path, row: dict) -> None:
    RunFolder(run_dir).append_metrics(row)


__all__ = ["CHECKPOINT", "RUN_FORMAT", "RUN_VERSION", "append_metrics", "load_tensors", "load_tensors_with_metadata",
           "optimizer_tensors", "read_run", "restore_optimizer", "save_tensors", "write_run"]
