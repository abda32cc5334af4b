"""Lines per second for parsing, interpreting and planning a 100,000-line program.

Usage::

    python benchmarks/gcode.py                 # 100,000 lines, 3 repeats
    python benchmarks/gcode.py --lines 24000   # the size of LinuxCNC's quoted figure
    python benchmarks/gcode.py --keep prog.nc  # also write the program
    python benchmarks/gcode.py --arcs 280000   # a dry run of 11 M arc chords: time, memory

The program is what a CAM stage writes for a router sheet, generated deterministically:
a preamble (G21 G90 G17 G94, spindle on, dwell), then parts one after another, each a
rapid to its start, a plunge, an outline of G1 moves at the feed, two holes as G2 arcs
(I/J form), a retract, and a comment with its id; about 3 % of the lines are comments.

fabkit's figures are the best of ``--repeats`` runs of each stage:
``parse_program`` (text -> blocks), ``interpret`` (blocks -> motions, GRBL's rules),
``plan`` (motions -> times, GRBL's planner with arcs split by $12) and all three.

``--arcs N`` dry-runs (``fabkit.gcode.simulate.simulate``) a program of N quarter-circle
arcs of 10 mm radius at GRBL's default $12 = 0.002 mm, 39 chords each, and prints the
chords, the time and the process's peak resident memory, next to the figures of the
code before the planner worked in chunks (2026-12-25, ``fabkit simulate`` on 280,000
arcs: 3.14 GB, 18.8 s).

The peer is LinuxCNC's stand-alone RS274NGC interpreter (``rs274``, Debian package
linuxcnc-uspace): when it is on the PATH, the script runs it on the same program
(the file renamed .ngc) and prints its wall time, start-up included. The reference
figure quoted in the issue is 24,000 lines in 0.17 s.
"""

from __future__ import annotations

import argparse
import math
import shutil
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from fabkit.gcode.interpreter import interpret
from fabkit.gcode.machine import load_machine
from fabkit.gcode.parser import parse_program
from fabkit.gcode.planner import plan

GOAL_LINES_PER_S = 100_000


def make_program(n_lines: int, seed: int = 0) -> str:
    """A router program of about ``n_lines`` lines (see the module docstring)."""
    rng = np.random.default_rng(seed)
    out = [
        "(fabkit benchmark program)",
        "G21 G90 G17 G94",
        "G0 Z5.000",
        "M3 S18000",
        "G4 P2",
    ]
    part = 0
    while len(out) < n_lines - 4:
        part += 1
        cx, cy = rng.uniform(30, 570), rng.uniform(30, 370)
        r = rng.uniform(10, 25)
        k = int(rng.integers(8, 40))
        angles = np.sort(rng.uniform(0, 2 * math.pi, k))
        radii = r * rng.uniform(0.8, 1.0, k)
        xs, ys = cx + radii * np.cos(angles), cy + radii * np.sin(angles)
        out.append(f"(part B{part})")
        out.append(f"G0 X{xs[0]:.3f} Y{ys[0]:.3f}")
        out.append("G1 Z-6.500 F300")
        out.extend(
            f"G1 X{x:.3f} Y{y:.3f} F1500" if i == 0 else f"X{x:.3f} Y{y:.3f}"
            for i, (x, y) in enumerate(zip(xs[1:], ys[1:], strict=True))
        )
        out.append(f"X{xs[0]:.3f} Y{ys[0]:.3f}")
        out.append("G0 Z5.000")
        for hx in (cx - 0.4 * r, cx + 0.4 * r):
            out.append(f"G0 X{hx + 2.0:.3f} Y{cy:.3f}")
            out.append("G1 Z-6.500 F300")
            out.append(f"G2 X{hx + 2.0:.3f} Y{cy:.3f} I-2.000 J0.000 F800")
            out.append("G0 Z5.000")
    out = out[: max(n_lines - 4, 5)]
    out += ["G0 Z10.000", "M5", "G0 X0 Y0", "M30"]
    return "\n".join(out) + "\n"


def best_of(repeats: int, fn):
    best, result = math.inf, None
    for _ in range(repeats):
        t = time.perf_counter()
        result = fn()
        best = min(best, time.perf_counter() - t)
    return best, result


def run_rs274(text: str, repeats: int = 1) -> float | None:
    """Wall time of LinuxCNC's stand-alone interpreter on ``text``, or None."""
    tool = shutil.which("rs274")
    if tool is None:
        return None
    with tempfile.TemporaryDirectory() as tmp:
        src = Path(tmp) / "prog.ngc"
        src.write_text(text.replace("M30\n", "M2\n"))
        wall = math.inf
        for _ in range(repeats):  # best of, as fabkit's stages are timed
            t = time.perf_counter()
            done = subprocess.run(  # canonical-command output to /dev/null, as timed
                [tool, "-g", "-n", "0", str(src), "/dev/null"],
                stdin=subprocess.DEVNULL,
                capture_output=True,
                text=True,
                check=False,
                timeout=600,
                cwd=tmp,
            )
            wall = min(wall, time.perf_counter() - t)
            if done.returncode != 0:
                break
    if done.returncode != 0:
        print(
            f"rs274 failed ({done.returncode}): {done.stderr[-300:]}", file=sys.stderr
        )
        return None
    return wall


def arc_program(n_arcs: int) -> str:
    """``n_arcs`` quarter circles of 10 mm radius round (50, 50), one after another."""
    corners = [(60.0, 50.0), (50.0, 60.0), (40.0, 50.0), (50.0, 40.0)]
    out = ["G21 G90 G17", "G0 Z5", "G0 X60 Y50", "M3 S10000", "G1 Z-1 F300", "F1000"]
    for k in range(n_arcs):
        (x0, y0), (x1, y1) = corners[k % 4], corners[(k + 1) % 4]
        out.append(f"G3 X{x1:g} Y{y1:g} I{50.0 - x0:g} J{50.0 - y0:g}")
    out += ["G0 Z5", "M5", "M2"]
    return "\n".join(out) + "\n"


def arcs_benchmark(n_arcs: int, machine_name: str) -> int:
    """The dry run of :func:`arc_program`: chords, seconds and peak memory."""
    import resource

    from fabkit.gcode.simulate import simulate

    text = arc_program(n_arcs)
    machine = load_machine(machine_name)
    t = time.perf_counter()
    sim = simulate(text, machine)
    seconds = time.perf_counter() - t
    peak_mb = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        f"program: {n_arcs:,} arcs, {len(sim.plan.segments):,} chords, {machine.name}"
    )
    print(f"dry run {seconds:.1f} s, peak resident memory {peak_mb:,.0f} MB")
    print(
        "before the chunked planner (2026-12-25, fabkit simulate): 280,000 arcs in "
        "18.8 s, 3,140 MB"
    )
    if sim.errors:
        print(f"errors: {sim.errors[0]}")
    return 0


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lines", type=int, default=100_000)
    ap.add_argument(
        "--arcs", type=int, default=None, help="dry-run this many arcs instead"
    )
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--machine", default="generic-router-800")
    ap.add_argument("--keep", type=Path, help="also write the program here")
    args = ap.parse_args()
    if args.arcs is not None:
        return arcs_benchmark(args.arcs, args.machine)

    text = make_program(args.lines)
    n = text.count("\n")
    if args.keep:
        args.keep.write_text(text)
    machine = load_machine(args.machine)
    kin = machine.kinematics

    t_parse, (blocks, errors) = best_of(args.repeats, lambda: parse_program(text))
    assert not errors, errors[:3]
    t_interp, program = best_of(args.repeats, lambda: interpret(blocks))
    assert not program.errors, program.errors[:3]
    motions = program.motions
    t_plan, timing = best_of(args.repeats, lambda: plan(motions, kin))

    def all_stages():
        b, _ = parse_program(text)
        return plan(interpret(b).motions, kin)

    t_all, _ = best_of(args.repeats, all_stages)
    print(f"program: {n:,} lines, {len(motions):,} motions, machine {machine.name}")
    print(f"{'stage':<28}{'seconds':>10}{'lines/s':>14}")
    for name, t in (
        ("parse_program", t_parse),
        ("interpret", t_interp),
        ("plan (GRBL model)", t_plan),
        ("all three", t_all),
    ):
        print(f"{name:<28}{t:>10.3f}{n / t:>14,.0f}")
    rs = run_rs274(text, args.repeats)
    if rs is None:
        print(
            "rs274 (LinuxCNC)            not installed (apt-get install linuxcnc-uspace)"
        )
    else:
        print(f"{'rs274 (LinuxCNC), wall':<28}{rs:>10.3f}{n / rs:>14,.0f}")
    print("reference: LinuxCNC's rs274, 24,000 lines in 0.17 s (141,000 lines/s)")
    verdict = "met" if n / t_all >= GOAL_LINES_PER_S else "NOT met"
    print(f"goal: >= {GOAL_LINES_PER_S:,} lines/s for all three: {verdict}")
    print(f"estimated machine time: {timing.total_s / 60:.1f} min")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
