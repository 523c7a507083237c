"""The process group a training run joins under ``torchrun --nproc_per_node=K``.

With ``WORLD_SIZE > 1`` in the environment, :meth:`DistributedContext.from_env` joins a process group
(gloo on CPU, nccl on GPU); the training loop then wraps each network in DistributedDataParallel,
splits the batch between ranks and lets rank 0 alone write checkpoints. Without it, one process.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field

import torch

from nr_reloc.config import ConfigError


@dataclass
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(default_factory=lambda: torch.device("cpu"))
    owns_group: bool = False

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, device: str = "auto") -> "DistributedContext":
        """Join the process group torchrun describes in the environment (WORLD_SIZE, RANK, LOCAL_RANK)."""
        use_cuda = torch.cuda.is_available() if device == "auto" else device == "cuda"
        if device == "cuda" and not torch.cuda.is_available():
            raise ConfigError("device 'cuda' requested but no GPU is available")
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls(0, 1, torch.device("cuda" if use_cuda else "cpu"))
        import torch.distributed as dist

        local = int(os.environ.get("LOCAL_RANK", "0"))
        dev = torch.device(f"cuda:{local}") if use_cuda else torch.device("cpu")
        if use_cuda:
            torch.cuda.set_device(dev)
        owns = False
        if not dist.is_initialized():
            dist.init_process_group(backend="nccl" if use_cuda else "gloo")
            owns = True
        return cls(dist.get_rank(), dist.get_world_size(), dev, owns)

    def barrier(self) -> None:
        if self.world_size > 1:
            import torch.distributed as dist

            dist.barrier()

    def all_mean(self, values: list[float]) -> list[float]:
        if self.world_size == 1:
            return values
        import torch.distributed as dist

        t = torch.tensor(values, dtype=torch.float64, device=self.device)
        dist.all_reduce(t)
        return (t / self.world_size).tolist()

    def weight_spread(self, net: torch.nn.Module) -> float:
        """Largest difference between any rank's copy of ``net``'s floating-point state and rank 0's.

        DistributedDataParallel keeps the copies equal; only rank 0 writes checkpoints, so a spread
        means the saved model is not the one every rank trained. 0.0 with one process.
        """
        if self.world_size == 1:
            return 0.0
        import torch.distributed as dist

        flat = torch.cat([v.detach().reshape(-1).to(torch.float64) for v in net.state_dict().values() if v.is_floating_point()])
        flat = flat.to(self.device)
        ref = flat.clone()
        dist.broadcast(ref, 0)
        spread = (flat - ref).abs().max().reshape(1)
        dist.all_reduce(spread, op=dist.ReduceOp.MAX)
        return float(spread.item())

    def close(self) -> None:
        if self.owns_group:
            import gc

            import torch.distributed as dist

            # DistributedDataParallel wrappers sit in reference cycles and hold the process group:
            # collected only at some later garbage collection, at worst during interpreter
            # shutdown, where tearing down gloo's threads can abort the process (SIGABRT after a
            # finished run). Collect them while the group is still whole.
            gc.collect()
            dist.destroy_process_group()
