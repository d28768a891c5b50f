"""distributed.average_gradients (SFT under torchrun) on two real gloo ranks; the one --device rule of SFT and RFT."""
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


def test_resolve_device_is_one_rule_for_sft_and_rft(monkeypatch):
    from diffadapter_agent.training.distributed import resolve_device

    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert resolve_device("auto", DistInfo()) == torch.device("cpu")
    assert resolve_device("auto", DistInfo(1, 2, 1)) == torch.device("cpu")
    assert resolve_device("cpu", DistInfo(1, 2, 1)) == torch.device("cpu")
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    assert resolve_device("auto", DistInfo()) == torch.device("cuda:0")  # one process: an explicit index too
    assert resolve_device("auto", DistInfo(1, 2, 1)) == torch.device("cuda:1")  # the rank's own GPU
    assert resolve_device("cuda", DistInfo(1, 2, 1)) == torch.device("cuda:1")  # a bare cuda under torchrun
    assert resolve_device("cuda", DistInfo()) == torch.device("cuda")  # one process: as given
    assert resolve_device("cuda:0", DistInfo(1, 2, 1)) == torch.device("cuda:0")  # an index: as given
