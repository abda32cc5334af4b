"""Travel and machine time per sheet: the optimised visiting order against part order.

Usage::

    python benchmarks/cam.py                       # bunny.obj, k = 100, router
    python benchmarks/cam.py --material plywood-3mm --machine diode-laser-400

Builds the bunny.obj job as ``fabkit design`` + ``fabkit parts`` do (k = 100, 1000 mm
tall, beams 40 mm, the material's sheets), then writes each sheet's program twice
with :mod:`fabkit.fab.cam`: once in the order :func:`fabkit.fab.order.visit_order`
finds (nearest neighbour, then 2-opt and Or-opt, per phase: labels, holes,
outlines), once in the plain order of the parts on the sheet. Both are timed by the
simulator (GRBL's planner model for the machine). Printed per sheet: rapid travel
and estimated time for both, and the saving.
"""

from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

from fabkit.cli import main as fabkit
from fabkit.fab.cam import laser_program, router_program
from fabkit.fab.material import load_material
from fabkit.gcode.machine import load_machine
from fabkit.gcode.simulate import simulate
from fabkit.pipeline import sheet_parts_of


def main() -> int:
    here = Path(__file__).resolve().parent
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument(
        "--mesh",
        type=Path,
        default=here.parent.parent / "shared" / "meshes" / "bunny.obj",
    )
    ap.add_argument("--material", default="plywood-6mm")
    ap.add_argument("--machine", default="generic-router-800")
    args = ap.parse_args()
    if not args.mesh.is_file():
        print(f"{args.mesh}: not found (pass --mesh)", file=sys.stderr)
        return 1
    material = load_material(args.material)
    machine = load_machine(args.machine)
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "job"
        argv = ["design", str(args.mesh), "--sites", "100", "--size", "1000"]
        argv += ["--up", "+Y", "--no-picture", "-o", str(out)]
        if fabkit(argv) or fabkit(
            ["parts", str(out), "--material", args.material, "--no-picture"]
        ):
            return 1
        doc = json.loads((out / "parts.json").read_text())
    make = laser_program if machine.is_laser else router_program
    sheets = sheet_parts_of(doc)
    n = len(sheets)
    print(
        f"\n{args.mesh.name}, k = 100: {n} sheets of {material.name} on {machine.name}"
    )
    head = f"{'sheet':>5} {'parts':>6} {'travel plain m':>15} {'optimised m':>12} {'saved':>6}"
    print(head + f" {'time plain':>11} {'optimised':>10} {'saved':>6} {'order s':>8}")
    totals = [0.0, 0.0, 0.0, 0.0]
    for k in range(1, n + 1):
        parts = sheets.get(k, [])
        t0 = time.perf_counter()
        best = make(parts, material, machine, sheet=k, sheets=n)
        t_order = time.perf_counter() - t0
        plain = make(parts, material, machine, sheet=k, sheets=n, optimise=False)
        sim_best, sim_plain = (
            simulate(best.text, machine),
            simulate(plain.text, machine),
        )
        if not (sim_best.ok and sim_plain.ok):
            print(f"sheet {k}: a program fails the dry run", file=sys.stderr)
            return 1
        row = (sim_plain.rapid_mm, sim_best.rapid_mm, sim_plain.time_s, sim_best.time_s)
        totals = [a + b for a, b in zip(totals, row, strict=True)]
        print(
            f"{k:>5} {len(parts):>6} {row[0] / 1000:>15.1f} {row[1] / 1000:>12.1f} "
            f"{100 * (1 - row[1] / row[0]):>5.0f}% {row[2] / 60:>9.1f} m {row[3] / 60:>8.1f} m "
            f"{100 * (1 - row[3] / row[2]):>5.0f}% {t_order:>8.2f}"
        )
    print(
        f"{'all':>5} {'':>6} {totals[0] / 1000:>15.1f} {totals[1] / 1000:>12.1f} "
        f"{100 * (1 - totals[1] / totals[0]):>5.0f}% {totals[2] / 60:>9.1f} m "
        f"{totals[3] / 60:>8.1f} m {100 * (1 - totals[3] / totals[2]):>5.0f}%"
    )
    print(
        "travel: rapids as simulated (all moves at the safe height); time: GRBL planner"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
