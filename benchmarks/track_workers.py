"""``fusion-adapter track`` speed per tracker at 1 and 2 worker processes and 1 or 2 threads each, side by side.

Each configuration runs the command as a user does (a fresh process, the bundled weights, a synthetic TOTB-layout
benchmark) into a fresh results folder; configurations alternate round by round, so that load from other processes
hits them alike, and the median over rounds is reported. Two figures per run:

- tracker FPS: what ``track`` prints (frames over the seconds spent inside ``initialize`` / ``track``, summed over
  the workers), i.e. the speed of one worker;
- throughput: frames over the command's wall-clock time, start-up, decoding and the workers' start included.

    .venv/bin/python benchmarks/track_workers.py [--benchmark runs/bench/totb-mini] [--split 'totem-test&videos:1']
        [--trackers tomp_tiny dimp_tiny atom_tiny] [--configs 1x1 1x2 2x1 2x2] [--rounds 2]

A configuration ``WxT`` runs ``--workers W --threads T``; ``default`` runs neither option (the command's own choice).
A run past ``--timeout`` seconds is reported as such.
"""

from __future__ import annotations

import argparse
import math
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

FPS_LINE = re.compile(r"tracked \d+ sequence\(s\), (\d+) frames at ([\d.]+) FPS")


def render(benchmark: Path, preset: str) -> None:
    from fusion_adapter.data.synthetic import render_benchmark

    render_benchmark(benchmark, preset=preset, seed=0)


def run_once(tracker: str, config: str, benchmark: Path, split: str, out: Path, timeout: float) -> tuple[float, float]:
    """(tracker FPS, throughput in frames per wall-clock second) of one ``track`` command; (nan, nan) when it ran
    past ``timeout`` seconds, (inf, inf) when the command refused the configuration (exit status 1)."""
    options = []
    if config != "default":
        workers, threads = config.split("x")
        options = ["--workers", workers, "--threads", threads]
    command = [sys.executable, "-m", "fusion_adapter.cli", "track", "--tracker", tracker, "--pretrained",
               "--dataset-root", str(benchmark), "--split", split, "--out", str(out), *options]  # fmt: skip
    env = {k: v for k, v in os.environ.items() if k not in ("OMP_NUM_THREADS", "MKL_NUM_THREADS")}
    start = time.perf_counter()
    try:
        done = subprocess.run(
            command, capture_output=True, text=True, env={**env, "TQDM_DISABLE": "1"}, check=True, timeout=timeout
        )
    except subprocess.TimeoutExpired:
        return math.nan, math.nan
    except subprocess.CalledProcessError as failed:
        print(f"{tracker} {config}: {failed.stderr.strip().splitlines()[-1]}", flush=True)
        return math.inf, math.inf
    wall = time.perf_counter() - start
    match = FPS_LINE.search(done.stdout)
    if match is None:
        raise SystemExit(f"no FPS line in the output of {' '.join(command)}:\n{done.stdout}\n{done.stderr}")
    return float(match.group(2)), int(match.group(1)) / wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--benchmark", type=Path, default=Path("runs/bench/totb-mini"))
    parser.add_argument("--preset", default="totb-mini", help="rendered into --benchmark when it is not there")
    parser.add_argument("--split", default="totem-test&videos:1")
    parser.add_argument("--trackers", nargs="+", default=["tomp_tiny", "dimp_tiny", "atom_tiny"])
    parser.add_argument("--configs", nargs="+", default=["1x1", "1x2", "2x1", "2x2"])
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--timeout", type=float, default=300, help="seconds after which a run counts as too slow")
    args = parser.parse_args()
    render(args.benchmark, args.preset)
    results: dict[tuple[str, str], list[tuple[float, float]]] = {}
    with tempfile.TemporaryDirectory() as scratch:
        for round_index in range(args.rounds):
            for tracker in args.trackers:
                for config in args.configs:
                    out = Path(scratch) / f"{tracker}-{config}-{round_index}"
                    results.setdefault((tracker, config), []).append(
                        run_once(tracker, config, args.benchmark, args.split, out, args.timeout)
                    )
                    fps, throughput = results[(tracker, config)][-1]
                    print(f"round {round_index}: {tracker} {config}: {fps:.1f} FPS, {throughput:.1f} frames/s wall",
                          flush=True)  # fmt: skip
    print(f"\nload average after the runs: {os.getloadavg()[0]:.1f}\n")
    header = " | ".join(f"{c} FPS / wall" for c in args.configs)
    print(f"| tracker | {header} |")
    print("|---|" + "---|" * len(args.configs))
    for tracker in args.trackers:
        cells = []
        for config in args.configs:
            runs = results[(tracker, config)]
            finished = [r for r in runs if math.isfinite(r[0])]
            if any(math.isinf(r[0]) for r in runs):
                cells.append("refused")
            elif not finished:
                cells.append(f"> {args.timeout:.0f} s")
            else:
                fps, wall = (statistics.median(r[i] for r in finished) for i in (0, 1))
                late = f" ({len(runs) - len(finished)} of {len(runs)} runs > {args.timeout:.0f} s)" * (
                    len(finished) < len(runs)
                )
                cells.append(f"{fps:.1f} / {wall:.1f}{late}")
        print(f"| {tracker} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
