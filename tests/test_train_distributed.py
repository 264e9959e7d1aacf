"""Data-parallel training on CPU with gloo: ranks stay identical and only rank 0 writes files."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import time
from datetime import timedelta
from pathlib import Path

import pytest
import torch
import torch.distributed as dist
import torch.multiprocessing as mp

from tests.helpers import TINY_RECIPE, tiny_recipe

STEPS = [{"name": "fused", "epochs": 1, "samples_per_epoch": 4, "batch_size": 2, "lr": 1e-3}]
TIMEOUT_S = 120


def free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def _worker(rank: int, world: int, port: int, root: str, base: str) -> None:
    from fusion_adapter.train import TwoStepTrainer, build_fused

    torch.set_num_threads(1)
    dist.init_process_group(
        "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank, world_size=world, timeout=timedelta(seconds=60)
    )
    try:
        recipe = tiny_recipe(Path(root), steps=STEPS)
        fused = build_fused(recipe)
        if rank == 1:  # a different start: the trainer must broadcast rank 0's weights
            with torch.no_grad():
                next(fused.adapter.parameters()).add_(1.0)
        initial = torch.cat([p.detach().reshape(-1).clone() for p in fused.adapter.parameters()])
        result = TwoStepTrainer(fused, recipe, out_dir=Path(base) / f"rank{rank}", progress=False).fit()
        flat = torch.cat([p.detach().reshape(-1) for p in fused.adapter.parameters()])
        gathered = [torch.empty_like(flat) for _ in range(world)]
        dist.all_gather(gathered, flat)
        report = {
            "identical": all(torch.equal(gathered[0], g) for g in gathered),
            "trained": not torch.equal(flat, initial),
            "steps": result.steps,
            "adapter_dir": None if result.adapter_dir is None else str(result.adapter_dir),
        }
        (Path(base) / f"report{rank}.json").write_text(json.dumps(report))
    finally:
        dist.destroy_process_group()


@pytest.fixture(scope="module")
def root(synthetic_tiny) -> Path:
    return synthetic_tiny


def test_two_gloo_ranks_hold_identical_adapters_and_only_rank0_writes(root, tmp_path):
    context = mp.start_processes(
        _worker, args=(2, free_port(), str(root), str(tmp_path)), nprocs=2, join=False, start_method="spawn"
    )
    deadline = time.monotonic() + TIMEOUT_S
    try:
        while not context.join(timeout=1):
            if time.monotonic() > deadline:
                pytest.fail(f"distributed training did not finish within {TIMEOUT_S} s")
    finally:
        for process in context.processes:
            if process.is_alive():
                process.kill()
    reports = [json.loads((tmp_path / f"report{r}.json").read_text()) for r in range(2)]
    assert all(r["identical"] and r["trained"] and r["steps"] == 2 for r in reports)
    assert reports[0]["adapter_dir"] and reports[1]["adapter_dir"] is None
    assert (tmp_path / "rank0" / "adapter" / "adapter.safetensors").is_file()
    assert (tmp_path / "rank0" / "checkpoints" / "epoch-0001.safetensors").is_file()
    assert not (tmp_path / "rank1").exists()


def test_torchrun_runs_the_train_command(root, tmp_path):
    recipe = tmp_path / "tiny.toml"
    recipe.write_text(
        TINY_RECIPE.replace("epochs = 2", "epochs = 1").replace("samples_per_epoch = 4", "samples_per_epoch = 2")
    )
    out = tmp_path / "out"
    command = [
        sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
        "-m", "fusion_adapter.cli", "train", str(recipe), "--data", f"synthetic={root}", "--out", str(out), "--quiet",
    ]  # fmt: skip
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    done = subprocess.run(command, capture_output=True, text=True, timeout=TIMEOUT_S, env=env, cwd=tmp_path)
    assert done.returncode == 0, done.stderr[-3000:]
    assert done.stdout.count("adapter saved to") == 1  # rank 0 reports, rank 1 stays quiet
    steps = [json.loads(line) for line in (out / "metrics.jsonl").read_text().splitlines()]
    assert [s["step"] for s in steps if "event" not in s] == [1, 2]
    assert (out / "adapter" / "adapter.json").is_file()
