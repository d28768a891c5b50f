"""Device resolution and the few collective operations SFT and RFT need under ``torchrun`` (one process: every
collective is a no-op).

Both training loops keep the full model on every rank and never wrap it in ``DistributedDataParallel``: the
model's two-stage forward (a frozen condition pass, then the trajectory tokens) and RFT's one-scene-at-a-time
backward would fight DDP's per-backward hooks. Instead each rank accumulates its own gradient and the ranks
combine them with **one flat all-reduce per optimizer step**; clipping and the optimizer step then run on
identical gradients, so the weights stay equal on every rank.

Process group: NCCL when CUDA is available (each rank on ``cuda:LOCAL_RANK``), gloo on CPU. The timeout is long
(3 h) because ranks wait at a barrier while the feature cache of a large split is built.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from datetime import timedelta
from functools import reduce
from typing import Any, Sequence

import numpy as np
import torch

GROUP_TIMEOUT = timedelta(hours=3)  # [h] waits at barriers while caches are built


@dataclass(frozen=True)
class DistInfo:
    rank: int = 0
    world_size: int = 1
    local_rank: int = 0
    owns_group: bool = False  # this module created the process group (and destroys it at the end)

    @property
    def is_main(self) -> bool:
        return self.rank == 0


def init_distributed() -> DistInfo:
    """Join the process group when launched by torchrun (env RANK/WORLD_SIZE); a no-op for one process."""
    world = int(os.environ.get("WORLD_SIZE", "1"))
    if world <= 1:
        return DistInfo()
    import torch.distributed as dist

    owns = not dist.is_initialized()
    if owns:
        backend = "nccl" if torch.cuda.is_available() else "gloo"
        if backend == "nccl":
            torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
        dist.init_process_group(backend=backend, timeout=GROUP_TIMEOUT)
    return DistInfo(dist.get_rank(), dist.get_world_size(), int(os.environ.get("LOCAL_RANK", "0")), owns)


def shutdown(info: DistInfo) -> None:
    """Destroy the process group if :func:`init_distributed` created it."""
    if info.owns_group:
        import torch.distributed as dist

        dist.destroy_process_group()


def check_device(name: str | torch.device) -> torch.device:
    """``name`` as a torch device that exists here; ValueError naming the problem otherwise.

    Catches what torch would report later with a traceback: an unknown device string (``bogus``), ``cuda``
    without a usable CUDA (a CPU-only torch or no GPU), and a GPU index beyond the visible devices.
    """
    try:
        device = torch.device(name)
    except (RuntimeError, TypeError):
        raise ValueError(f"unknown device {str(name)!r}: use cpu, cuda, cuda:N (or auto where offered)") from None
    if device.type == "cuda":
        if not torch.cuda.is_available():
            why = "this torch is built without CUDA" if torch.version.cuda is None else "no CUDA GPU is visible"
            raise ValueError(f"device {str(name)!r} requested but CUDA is not available ({why}); use --device cpu")
        count = torch.cuda.device_count()
        if device.index is not None and device.index >= count:
            raise ValueError(f"device {str(name)!r} does not exist: {count} CUDA device(s) are visible")
    elif device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"device {str(name)!r} requested but MPS is not available here; use --device cpu")
    elif device.type not in ("cpu", "meta", "mps"):
        raise ValueError(f"unsupported device {str(name)!r}: use cpu, cuda or cuda:N")
    return device


def resolve_device(name: str, info: DistInfo = DistInfo()) -> torch.device:
    """The device of this process for a ``--device`` value (SFT, RFT and every other torchrun-aware entry point).

    * ``auto``: ``cuda:LOCAL_RANK`` when CUDA is available (``cuda:0`` for one process), else ``cpu``;
    * ``cuda`` under torchrun (world size > 1): ``cuda:LOCAL_RANK``, so that the ranks never share GPU 0;
    * anything else as given, checked by :func:`check_device` (a clear ValueError for a device that is not here).
    """
    if name == "auto":
        return torch.device(f"cuda:{info.local_rank}") if torch.cuda.is_available() else torch.device("cpu")
    if name == "cuda" and info.world_size > 1:
        return check_device(f"cuda:{info.local_rank}")
    return check_device(name)


def barrier(info: DistInfo) -> None:
    if info.world_size > 1:
        import torch.distributed as dist

        dist.barrier()


def agree(flag: bool, info: DistInfo) -> bool:
    """True on every rank when it is true on any (so that all ranks stop at the same step)."""
    if info.world_size <= 1:
        return flag
    import torch.distributed as dist

    value = torch.tensor([1.0 if flag else 0.0], device=_collective_device())
    dist.all_reduce(value, op=dist.ReduceOp.MAX)
    return bool(value.item() > 0)


def average_gradients(params: Sequence[torch.nn.Parameter], info: DistInfo) -> None:
    """All-reduce (mean) the gradients of `params` across ranks: :func:`sum_gradients`, then divide by the ranks."""
    if info.world_size <= 1:
        return
    sum_gradients(params, info)
    for p in params:
        if p.grad is not None:
            p.grad.div_(info.world_size)


def sum_gradients(params: Sequence[torch.nn.Parameter], info: DistInfo) -> None:
    """All-reduce (sum) the gradients of `params` across ranks in one flat buffer.

    For a loop whose ranks scale their losses by *global* counts, so that the sum is the global mean. A parameter
    that has no gradient on any rank keeps ``grad = None`` (the optimizer then skips it, exactly as a single
    process would): one presence flag per parameter travels at the end of the same buffer.
    """
    if info.world_size <= 1 or not params:
        return
    import torch.distributed as dist

    dtype = reduce(torch.promote_types, [p.dtype for p in params])
    device = params[0].device
    present = torch.tensor([float(p.grad is not None) for p in params], dtype=dtype, device=device)  # (n_params,)
    flat = torch.cat([(p.grad if p.grad is not None else torch.zeros_like(p)).reshape(-1).to(dtype)
                      for p in params] + [present])
    dist.all_reduce(flat)
    flags = flat[-len(params):].cpu().tolist()
    offset = 0
    for p, flag in zip(params, flags):
        n = p.numel()
        p.grad = flat[offset:offset + n].view_as(p).to(p.dtype).clone() if flag > 0 else None
        offset += n


def broadcast_parameters(params: Sequence[torch.nn.Parameter], info: DistInfo) -> None:
    """Make every rank start from rank 0's trainable weights."""
    if info.world_size <= 1:
        return
    import torch.distributed as dist

    with torch.no_grad():
        for p in params:
            dist.broadcast(p.data, src=0)


def all_reduce_sum(values: Sequence[float], info: DistInfo) -> np.ndarray:
    """Element-wise sum over ranks of a vector of floats (float64); the vector itself for one process."""
    local = np.asarray(values, dtype=np.float64)
    if info.world_size <= 1:
        return local
    import torch.distributed as dist

    buf = torch.as_tensor(local, device=_collective_device())
    dist.all_reduce(buf)
    return buf.cpu().numpy()


def gather_rows(values: Sequence[float], info: DistInfo) -> np.ndarray:
    """Every rank's vector of floats, stacked: shape (world_size, n), rank order (float64)."""
    local = np.asarray(values, dtype=np.float64)
    if info.world_size <= 1:
        return local[None]
    import torch.distributed as dist

    buf = torch.as_tensor(local, device=_collective_device())
    rows = [torch.empty_like(buf) for _ in range(info.world_size)]
    dist.all_gather(rows, buf)
    return torch.stack(rows).cpu().numpy()


def gather_objects(obj: Any, info: DistInfo) -> list[Any]:
    """Every rank's picklable ``obj``, in rank order (``[obj]`` for one process)."""
    if info.world_size <= 1:
        return [obj]
    import torch.distributed as dist

    out: list[Any] = [None] * info.world_size
    dist.all_gather_object(out, obj)
    return out


def _collective_device() -> torch.device:
    """Where small bookkeeping tensors must live for the current backend (NCCL: the rank's GPU)."""
    import torch.distributed as dist

    if dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")
