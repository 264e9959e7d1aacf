"""What ``import fusion_adapter`` costs: wall time (median of fresh interpreters), the package modules it loads, and
the same for the first registry call, which loads the built-in families and side branches.

``--src DIR`` times another source tree (e.g. an older checkout's ``src``) in the same interpreter, so that
before and after are measured side by side on one machine; ``import torch`` alone is the floor.

    .venv/bin/python benchmarks/import_time.py [--repeats 7] [--src OLD_CHECKOUT/src]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

PROBE = """
import json, sys, time
start = time.perf_counter()
import {module}
imported = time.perf_counter()
loaded = sum(m.startswith("fusion_adapter") for m in sys.modules)
{after}
finished = time.perf_counter()
print(json.dumps([imported - start, loaded, finished - imported,
                  sum(m.startswith("fusion_adapter") for m in sys.modules)]))
"""


def measure(src: Path | None, module: str, after: str, repeats: int) -> list[list[float]]:
    """One fresh interpreter per repeat: [import seconds, modules, first-use seconds, modules after]."""
    env = {**os.environ, "PYTHONDONTWRITEBYTECODE": "1"}
    if src is not None:
        env["PYTHONPATH"] = str(src.resolve())
    runs = []
    for _ in range(repeats):
        code = PROBE.format(module=module, after=after)
        done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, check=True)
        runs.append(json.loads(done.stdout.strip().splitlines()[-1]))
    return runs


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    parser.add_argument("--src", type=Path, action="append", default=[], help="another source tree to time too")
    args = parser.parse_args()
    print(f"{platform.processor() or platform.machine()}, python {platform.python_version()}, {args.repeats} runs")
    floor = measure(None, "torch", "", args.repeats)
    print(f"import torch: {statistics.median(r[0] for r in floor):.2f} s")
    first_use = "import fusion_adapter as fa\nfa.trackers.list(); fa.side_branches.list()"
    for src in [None, *args.src]:
        runs = measure(src, "fusion_adapter", first_use, args.repeats)
        name = "this checkout" if src is None else str(src)
        print(
            f"{name}: import fusion_adapter {statistics.median(r[0] for r in runs):.2f} s, "
            f"{int(runs[0][1])} package modules; first registry call +{statistics.median(r[2] for r in runs):.2f} s, "
            f"{int(runs[0][3])} modules"
        )


if __name__ == "__main__":
    main()
