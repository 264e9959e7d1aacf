"""Data-parallel helpers over torch.distributed (torchrun sets the environment; gloo on CPU, NCCL on CUDA).

Gradients are averaged with one all-reduce over a flat buffer of the trainable parameters after each
backward pass (the adapter is small, so overlapping communication with backward buys little), and
the initial trainable weights are broadcast from rank 0 so that every rank starts from the same ones.
"""

from __future__ import annotations

import os
from collections.abc import Iterable

import torch
import torch.distributed as dist


def is_distributed() -> bool:
    """True inside an initialised process group of more than one process."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def rank() -> int:
    """This process's rank (0 outside a process group)."""
    return dist.get_rank() if is_distributed() else 0


def world_size() -> int:
    """The number of processes training together (1 outside a process group)."""
    return dist.get_world_size() if is_distributed() else 1


def init_from_env(device: str = "auto") -> bool:
    """Join the process group torchrun describes (WORLD_SIZE > 1); returns whether one was joined."""
    if int(os.environ.get("WORLD_SIZE", "1")) <= 1 or (dist.is_available() and dist.is_initialized()):
        return is_distributed()
    use_cuda = torch.cuda.is_available() and device in ("auto", "cuda")
    if use_cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group(backend="nccl" if use_cuda else "gloo")
    return True


def local_device(device: str = "auto") -> torch.device:
    """The device this process trains on: its LOCAL_RANK's GPU when CUDA is used, else the CPU."""
    if device == "auto":
        device = "cuda" if torch.cuda.is_available() else "cpu"
    if device == "cuda":
        return torch.device(
            "cuda", int(os.environ.get("LOCAL_RANK", "0")) if is_distributed() else torch.cuda.current_device()
        )
    return torch.device(device)


def _communication_device(tensor: torch.Tensor) -> torch.device:
    return torch.device("cuda", torch.cuda.current_device()) if dist.get_backend() == "nccl" else tensor.device


def broadcast_parameters(parameters: Iterable[torch.Tensor]) -> None:
    """Copy rank 0's values of ``parameters`` to every rank."""
    if not is_distributed():
        return
    with torch.no_grad():
        for p in parameters:
            buffer = p.detach().to(_communication_device(p))
            dist.broadcast(buffer, src=0)
            p.copy_(buffer)


def average_gradients(parameters: Iterable[torch.Tensor]) -> None:
    """Replace every gradient by its mean over the ranks (a missing gradient counts as zero)."""
    if not is_distributed():
        return
    params = list(parameters)
    if not params:
        return
    grads = [p.grad if p.grad is not None else torch.zeros_like(p) for p in params]
    flat = torch.cat([g.reshape(-1) for g in grads]).to(_communication_device(params[0]))
    dist.all_reduce(flat)
    flat /= world_size()
    offset = 0
    for p, g in zip(params, grads, strict=True):
        count = g.numel()
        p.grad = flat[offset : offset + count].view_as(p).to(p.device, p.dtype)
        offset += count


def all_true(flag: bool, device: torch.device) -> bool:
    """Whether ``flag`` holds on every rank."""
    if not is_distributed():
        return flag
    value = torch.tensor([1.0 if flag else 0.0], device=_communication_device(torch.empty(0, device=device)))
    dist.all_reduce(value, op=dist.ReduceOp.MIN)
    return bool(value.item() > 0.5)


def mean_over_ranks(values: list[float], device: torch.device) -> list[float]:
    """The element-wise mean of ``values`` over the ranks."""
    if not is_distributed() or not values:
        return values
    tensor = torch.tensor(values, dtype=torch.float64, device=_communication_device(torch.empty(0, device=device)))
    dist.all_reduce(tensor)
    return (tensor / world_size()).tolist()


def gather_bytes(payload: torch.Tensor) -> list[torch.Tensor]:
    """Every rank's uint8 ``payload`` (all of the same length), in rank order."""
    if not is_distributed():
        return [payload]
    device = _communication_device(payload)
    pieces = [torch.empty_like(payload, device=device) for _ in range(world_size())]
    dist.all_gather(pieces, payload.to(device))
    return [p.cpu() for p in pieces]


def barrier() -> None:
    """Wait until every rank gets here (so that no rank reads a file rank 0 is still writing)."""
    if is_distributed():
        dist.barrier()
