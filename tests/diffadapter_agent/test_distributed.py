"""distributed.average_gradients (SFT under torchrun) on two real gloo ranks."""
import os
import socket

import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from diffadapter_agent.training.distributed import DistInfo, average_gradients


def _rank(rank: int, port: int) -> None:
    os.environ.update(MASTER_ADDR="127.0.0.1", MASTER_PORT=str(port))
    dist.init_process_group("gloo", rank=rank, world_size=2)
    try:
        a, b, c = (torch.nn.Parameter(torch.zeros(n)) for n in (3, 2, 1))
        a.grad = torch.full((3,), float(rank + 1))
        b.grad = torch.full((2,), 4.0) if rank == 0 else None  # a gradient on one rank only counts as zero on the other
        average_gradients([a, b, c], DistInfo(rank, 2))
        assert torch.equal(a.grad, torch.full((3,), 1.5)), a.grad
        assert torch.equal(b.grad, torch.full((2,), 2.0)), b.grad
        assert c.grad is None  # no gradient on any rank: skipped by the optimizer, as in one process
    finally:
        dist.destroy_process_group()


def test_average_gradients_is_the_mean_over_ranks():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    mp.start_processes(_rank, args=(port,), nprocs=2, start_method="spawn")  # raises if a rank fails
