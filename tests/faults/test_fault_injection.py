"""Fault injection: killed and interrupted training runs, full disks, two runs on one folder, trackers in threads.

A run of the tiny recipe (tomp_tiny + trans2seg_tiny on the synthetic benchmark, 3 epochs of 2 steps) is
started as the ``fusion-adapter train`` command in subprocesses that are interrupted (SIGINT), killed
(SIGKILL) at a step and killed inside a checkpoint write, each resumed by the next; the adapter that
finally comes out must be bit-identical to an uninterrupted run's.
"""

from __future__ import annotations

import errno
import json
import os
import shlex
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

import fusion_adapter as fa
from fusion_adapter import fileio
from fusion_adapter.checkpoint import CONFIG_FILE, WEIGHTS_FILE
from fusion_adapter.cli import main
from fusion_adapter.eval.runner import read_results, write_results
from fusion_adapter.train.checkpoints import read_run_checkpoint, write_run_checkpoint
from fusion_adapter.train.lock import LOCK_FILE, RunLock, RunLockedError
from tests.helpers import TINY_RECIPE, tiny_recipe
from tests.test_tomp_tracker import synthetic_sequence
from tests.test_train import train
from tests.tiny_models import tiny_adapter

TIMEOUT_S = 120

#: ``python -c DRIVER train ...`` runs the train command with a fault: FA_FAULT=wait stops at objective call
#: FA_AT until the file FA_GO exists (having written its pid to FA_READY), sigkill kills the process at that
#: call, kill-in-write kills it in the FA_AT-th checkpoint write, after the temporary file is complete.
DRIVER = r"""
import dataclasses, os, signal, sys, time
from pathlib import Path
import torch
torch.set_num_threads(1)
import fusion_adapter as fa
from fusion_adapter.train import trainer

mode, at = os.environ.get("FA_FAULT", ""), int(os.environ.get("FA_AT", "0"))

class Faulty:
    def __init__(self, objective):
        self.objective, self.calls = objective, 0
    def __getattr__(self, name):
        return getattr(self.__dict__["objective"], name)
    def loss(self, net, batch):
        self.calls += 1
        if self.calls == at and mode == "sigkill":
            os.kill(os.getpid(), signal.SIGKILL)
        if self.calls == at and mode == "wait":
            Path(os.environ["FA_READY"]).write_text(str(os.getpid()))
            deadline = time.monotonic() + 60
            while not Path(os.environ["FA_GO"]).exists() and time.monotonic() < deadline:
                time.sleep(0.01)
        return self.objective.loss(net, batch)

build = trainer.build_fused
def faulty_build(recipe, device="cpu"):
    fused = build(recipe, device)
    binding = dataclasses.replace(fused.binding, objective=Faulty(fused.binding.objective))
    return fa.attach(fused.detach(), fused.adapter, list(fused.side), tracker=binding)
trainer.build_fused = faulty_build

if mode == "kill-in-write":
    replace, writes = os.replace, []
    def killing_replace(src, dst):
        if Path(dst).parent.name == "checkpoints":
            writes.append(dst)
            if len(writes) == at:
                os.kill(os.getpid(), signal.SIGKILL)
        return replace(src, dst)
    os.replace = killing_replace

from fusion_adapter.cli import main
sys.argv = ["fusion-adapter", *sys.argv[1:]]
sys.exit(main(sys.argv[1:]))
"""


def _start(args: list[str], **fault: str) -> subprocess.Popen:
    env = {**os.environ, **{f"FA_{k.upper()}": str(v) for k, v in fault.items()}}
    return subprocess.Popen([sys.executable, "-c", DRIVER, *args], env=env, stdout=subprocess.PIPE,
                            stderr=subprocess.PIPE, text=True)


def _finish(process: subprocess.Popen) -> tuple[int, str]:
    _, err = process.communicate(timeout=TIMEOUT_S)
    return process.returncode, err


def _wait_for(path: Path, process: subprocess.Popen) -> None:
    deadline = time.monotonic() + TIMEOUT_S
    while not path.exists():
        if process.poll() is not None:
            raise AssertionError(f"the run ended before the fault point: {process.communicate()[1][-2000:]}")
        assert time.monotonic() < deadline, "the run never reached the fault point"
        time.sleep(0.02)


def _adapter_weights(directory: Path) -> dict[str, torch.Tensor]:
    return load_file(directory / WEIGHTS_FILE)


def test_interrupted_and_killed_runs_resume_to_the_weights_of_an_uninterrupted_run(synthetic_tiny, tmp_path, capsys):
    recipe_path = tmp_path / "tiny.toml"
    recipe_path.write_text(TINY_RECIPE)
    out = tmp_path / "run"
    argv = ["train", str(recipe_path), "--data", f"synthetic={synthetic_tiny}", "--out", str(out), "--quiet"]
    ready, go = tmp_path / "ready", tmp_path / "go"

    # 1. SIGINT during step 3 (epoch 2), while a second training on the same folder is refused
    first = _start(argv, fault="wait", at=3, ready=ready, go=go)
    _wait_for(ready, first)
    assert main(argv) == 1  # the second run: refused, the first one's files untouched
    refusal = capsys.readouterr().err
    assert refusal.startswith(f"error: {out} is in use by another training ({ready.read_text()} "), refusal
    assert (out / LOCK_FILE).read_text().split()[0] == ready.read_text()
    first.send_signal(signal.SIGINT)
    go.touch()
    code, err = _finish(first)
    line = err.strip().splitlines()[-1]
    assert code == 130 and line.startswith("interrupted: training stopped; the last checkpoint is "), err[-2000:]
    command = shlex.split(line.split("continue exactly with: ", 1)[1])
    assert command == ["fusion-adapter", *argv, "--resume"] and not (out / LOCK_FILE).exists()

    # 2. resumed, then SIGKILLed inside the end-of-epoch-2 checkpoint write (temporary file complete)
    code, err = _finish(_start(command[1:], fault="kill-in-write", at=1))
    assert code == -signal.SIGKILL, err[-2000:]
    names = sorted(p.name for p in (out / "checkpoints").iterdir())
    assert [n for n in names if not n.startswith(".")] == ["epoch-0001.safetensors", "interrupted.safetensors"]
    assert any(n.startswith(".epoch-0002.safetensors.") for n in names)  # the orphan, a name no reader takes
    assert (out / LOCK_FILE).exists()  # a killed run leaves its lock behind

    # 3. resumed again (taking over the stale lock) and SIGKILLed at step 5 (epoch 3), after epoch 2's checkpoint
    code, err = _finish(_start(command[1:], fault="sigkill", at=2))
    assert code == -signal.SIGKILL, err[-2000:]
    assert "left by a run that is no longer running" in (out / "train.log").read_text()
    _, state = read_run_checkpoint(out / "checkpoints" / "epoch-0002.safetensors")
    assert state["progress"]["step"] == 4

    # 4. resumed to the end in this process; the same adapter as a run never stopped
    assert main(command[1:]) == 0
    straight = train(tiny_recipe(synthetic_tiny), tmp_path / "straight")
    a, b = _adapter_weights(straight.adapter_dir), _adapter_weights(out / "adapter")
    assert a.keys() == b.keys() and all(torch.equal(a[k], b[k]) for k in a)
    steps = [json.loads(x)["step"] for x in (out / "metrics.jsonl").read_text().splitlines()]
    assert [s for s in steps if s] == sorted(s for s in steps if s) and max(steps) == 6
    assert not (out / LOCK_FILE).exists()


def test_a_training_folder_is_locked_while_a_run_holds_it_and_a_dead_owner_is_taken_over(tmp_path):
    out = tmp_path / "run"
    with RunLock(out) as held:
        assert held.path.read_text().split()[0] == str(os.getpid())
        with pytest.raises(RunLockedError, match=rf"in use by another training \({os.getpid()} .*delete .*{LOCK_FILE}"):
            RunLock(out).acquire()
    assert not (out / LOCK_FILE).exists() and not out.exists()  # released, and the folder it made removed
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    out.mkdir()
    (out / LOCK_FILE).write_text(f"{dead.stdout.strip()} {os.uname().nodename}\n")  # what a SIGKILL leaves
    lock = RunLock(out).acquire()
    assert lock.stale_owner.split()[0] == dead.stdout.strip()
    lock.release()


# --------------------------------------------------------------------------------------- full disk
def _full_disk(monkeypatch, when=lambda name: True) -> list[str]:
    """Make fileio's writes fail half-way with ENOSPC for files whose temporary name passes ``when``."""
    failed: list[str] = []
    real = fileio._write_all

    def write(handle, data: bytes) -> None:
        if when(handle.name):
            handle.write(data[: len(data) // 2])
            failed.append(handle.name)
            raise OSError(errno.ENOSPC, "No space left on device")
        real(handle, data)

    monkeypatch.setattr(fileio, "_write_all", write)
    return failed


def _no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if p.name.endswith(".tmp")]


def test_a_full_disk_during_a_checkpoint_write_keeps_the_previous_checkpoint(tmp_path, monkeypatch):
    path = tmp_path / "checkpoints" / "epoch-0001.safetensors"
    write_run_checkpoint(path, {"w": torch.ones(64)}, {"progress": {"step": 1}})
    _full_disk(monkeypatch)
    with pytest.raises(OSError, match="No space left"):
        write_run_checkpoint(path, {"w": torch.zeros(64)}, {"progress": {"step": 2}})
    tensors, meta = read_run_checkpoint(path)
    assert torch.equal(tensors["w"], torch.ones(64)) and meta["progress"]["step"] == 1
    assert _no_temporaries(tmp_path)


@pytest.mark.parametrize("failing", [WEIGHTS_FILE, CONFIG_FILE])
def test_a_full_disk_during_an_adapter_save_keeps_the_previous_pair(tmp_path, monkeypatch, failing):
    torch.manual_seed(0)
    old, new = tiny_adapter(), tiny_adapter()
    directory = fa.save_adapter(tmp_path / "adapter", old, epochs=1)
    _full_disk(monkeypatch, when=lambda name: f".{failing}." in name)
    with pytest.raises(OSError, match="No space left"):
        fa.save_adapter(directory, new, epochs=2)
    loaded, info = fa.load_adapter(directory)
    assert info.extra == {"epochs": 1}
    assert all(torch.equal(loaded.state_dict()[k], v) for k, v in old.state_dict().items())
    assert _no_temporaries(tmp_path)


def test_a_save_stopped_between_the_two_renames_is_refused_not_mixed(tmp_path, monkeypatch):
    directory = fa.save_adapter(tmp_path / "adapter", tiny_adapter(), epochs=1)
    real = os.replace

    def replace(src, dst):
        if Path(dst).name == CONFIG_FILE:
            raise OSError(errno.EIO, "Input/output error")
        real(src, dst)

    monkeypatch.setattr(os, "replace", replace)
    with pytest.raises(OSError):
        fa.save_adapter(directory, tiny_adapter(), epochs=2)  # new weights in place, the old description kept
    monkeypatch.undo()
    with pytest.raises(fa.FusionAdapterError, match="different saves"):
        fa.load_adapter(directory)  # a reader never gets weights the description does not describe
    assert _no_temporaries(tmp_path)


def test_a_full_disk_during_a_results_write_leaves_the_previous_results(tmp_path, monkeypatch):
    boxes = np.array([[1.0, 2.0, 3.0, 4.0], [2.0, 3.0, 4.0, 5.0]])
    path = write_results(tmp_path, "seq", boxes, [0.1, 0.2])
    for target in ("seq_time", "seq.txt"):
        with monkeypatch.context() as patched:
            _full_disk(patched, when=lambda name, target=target: f".{target}" in name)
            with pytest.raises(OSError, match="No space left"):
                write_results(tmp_path, "seq", boxes + 10, [0.3, 0.4])
        np.testing.assert_array_equal(read_results(path), boxes)
        assert _no_temporaries(tmp_path)


def test_a_full_disk_at_an_epoch_checkpoint_stops_the_run_and_resume_finishes_it(synthetic_tiny, tmp_path, monkeypatch):
    recipe = tiny_recipe(synthetic_tiny)
    with monkeypatch.context() as patched:
        _full_disk(patched, when=lambda name: ".epoch-0002.safetensors." in name)
        with pytest.raises(OSError, match="No space left"):
            train(recipe, tmp_path / "run")
    assert sorted(p.name for p in (tmp_path / "run" / "checkpoints").iterdir()) == ["epoch-0001.safetensors"]
    resumed = train(recipe, tmp_path / "run", resume=True)
    assert resumed.steps == 6 and not (tmp_path / "run" / LOCK_FILE).exists()


# ---------------------------------------------------------------------------- trackers in threads
def test_two_trackers_in_two_threads_on_one_fused_model_match_running_them_in_turn():
    torch.manual_seed(0)
    net = fa.trackers.create("tomp_tiny", pretrained=True)
    side = fa.side_branches.create("trans2seg_tiny", pretrained=True)
    adapter = fa.FeatureFusionAdapter.for_tracker("tomp_tiny", side, d_model=16, num_layers=1, nhead=2,
                                                  dim_feedforward=32, projection_dim=32)
    fused = fa.attach(net, adapter, side, tracker="tomp_tiny")
    sequences = [synthetic_sequence(frames=5, height=160, width=200, seed=seed, start=(40, 50)) for seed in (1, 2)]

    def run(images, boxes) -> list[tuple[list[float], float]]:
        tracker = fused.online_tracker()
        tracker.initialize(images[0], boxes[0])
        return [tracker.track(image) for image in images[1:]]

    in_turn = [run(*sequence) for sequence in sequences]
    results: dict[int, list] = {}
    errors: list[BaseException] = []
    barrier = threading.Barrier(2)

    def worker(index: int) -> None:
        try:
            barrier.wait()
            results[index] = run(*sequences[index])
        except BaseException as exc:  # reported below
            errors.append(exc)

    threads = [threading.Thread(target=worker, args=(i,)) for i in range(2)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(TIMEOUT_S)
    assert not errors, errors
    assert [results[0], results[1]] == in_turn
    assert in_turn[0] != in_turn[1]
    fused.detach()
