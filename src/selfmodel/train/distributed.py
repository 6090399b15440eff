"""Data-parallel training across processes (``torchrun``), on torch.distributed.

``selfmodel train`` started by ``torchrun --nproc_per_node N -m selfmodel.cli train ...`` runs
one process per rank: every rank builds the same model (rank 0's weights are broadcast when
the model is wrapped in DistributedDataParallel), draws its own batches from its own share of
the training poses, and gradients are averaged every step. Rank 0 alone keeps the clock (its
stop decision and elapsed time are broadcast every step, so all ranks follow one learning-rate
schedule), validates, and writes the run folder. Backend: NCCL on CUDA, gloo on the CPU.
"""

from __future__ import annotations

import os
from dataclasses import dataclass

import torch

from ..errors import SelfModelError


@dataclass
class Distributed:
    """This process's place in a (possibly single-process) training job."""

    rank: int = 0
    world: int = 1

    @property
    def lead(self) -> bool:
        """Whether this process writes the run folder (rank 0)."""
        return self.rank == 0

    @classmethod
    def from_env(cls, device: torch.device) -> "Distributed":
        """One process unless ``WORLD_SIZE`` > 1 (set by torchrun); then join the process group."""
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        if not dist.is_initialized():
            try:
                dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            except (RuntimeError, ValueError) as e:
                raise SelfModelError(f"cannot join the torchrun process group: {str(e).splitlines()[0]}") from None
        if device.type == "cuda":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        return cls(rank=dist.get_rank(), world=dist.get_world_size())

    def wrap(self, model: torch.nn.Module) -> torch.nn.Module:
        """The model to step with: DistributedDataParallel over ``model`` when world > 1."""
        if self.world <= 1:
            return model
        from torch.nn.parallel import DistributedDataParallel

        # parts far from every point of a batch leave their networks unused in that step
        return DistributedDataParallel(model, find_unused_parameters=True)

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def agree(self, stop: bool, spent_s: float) -> tuple[bool, float]:
        """Rank 0's stop decision and elapsed seconds, on every rank."""
        if self.world <= 1:
            return stop, spent_s
        import torch.distributed as dist

        t = torch.tensor([1.0 if stop else 0.0, spent_s], dtype=torch.float64)
        dist.broadcast(t, 0)
        return bool(t[0] > 0), float(t[1])

    def close(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            if dist.is_initialized():
                dist.destroy_process_group()
