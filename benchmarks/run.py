"""`fabkit run` on the bundled model with the default profiles: wall time per stage.

Runs the whole job as a user does (``python -m fabkit run -o TMP``, a fresh process,
pictures included) ``--repeat`` times and prints each stage's time, the total and the
goal of issue 9 (under 30 s on this machine). The peer figure is the paper's: Richter
& Alexa (2015, section 7) report that for their physical models "computation took a
few minutes" (tessellation and beams; no G-code or booklet).

    python benchmarks/run.py [--repeat 2]
"""

from __future__ import annotations

import argparse
import os
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

STAGE_RE = re.compile(r"^\s+(\w+)\s+done in ([\d.]+) s$")
GOAL_S = 30.0


def one_run(folder: Path) -> tuple[float, dict[str, float], str]:
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "fabkit", "run", "-o", str(folder / "spot")],
        capture_output=True,
        text=True,
        check=False,
        env={**os.environ, "MPLBACKEND": "Agg"},
    )
    wall = time.perf_counter() - start
    if done.returncode != 0:
        sys.exit(f"fabkit run failed ({done.returncode}):\n{done.stderr}")
    stages = {
        m.group(1): float(m.group(2))
        for line in done.stdout.splitlines()
        if (m := STAGE_RE.match(line))
    }
    summary = next(line for line in done.stdout.splitlines() if " parts (" in line)
    return wall, stages, summary


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeat", type=int, default=2)
    args = parser.parse_args()
    walls, per_stage = [], {}
    summary = ""
    for k in range(args.repeat):
        with tempfile.TemporaryDirectory() as tmp:
            wall, stages, summary = one_run(Path(tmp))
        walls.append(wall)
        for name, sec in stages.items():
            per_stage.setdefault(name, []).append(sec)
        print(f"run {k + 1}: {wall:.1f} s", flush=True)
    print(f"\nbundled model, default profiles, {os.cpu_count()} cores: {summary}")
    print(f"{'stage':<12}{'median s':>9}")
    for name, secs in per_stage.items():
        print(f"{name:<12}{statistics.median(secs):>9.1f}")
    total = statistics.median(walls)
    print(f"{'total':<12}{total:>9.1f}   (wall, process start to exit)")
    verdict = "met" if total < GOAL_S else "NOT met"
    print(f"goal: under {GOAL_S:g} s: {verdict}; the paper: a few minutes")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
