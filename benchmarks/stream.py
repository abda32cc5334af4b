"""Streaming throughput over the virtual GRBL throttled to a baud rate.

Usage::

    python benchmarks/stream.py                  # 3,000 short segments at 115200 baud
    python benchmarks/stream.py --lines 10000 --baud 57600

The virtual controller (``fabkit.control.virtual.VirtualGrbl``, speed "instant", so
motion never holds the stream back) reads at most baud / 10 bytes per second, like a
serial link with 8N1 framing: 11,520 bytes/s at 115200 baud. The same program of many
short G1 segments is streamed twice: by character counting
(``fabkit.control.stream.stream``, up to 127 bytes in flight) and by send-response
(one line, then wait for its ``ok``). Printed: lines per second, payload bytes per
second, and the share of the link's capacity. Goal: character counting at >= 95 %.
"""

from __future__ import annotations

import argparse
import time

from fabkit.control.protocol import Ok, clean_block
from fabkit.control.stream import GrblClient, stream
from fabkit.control.virtual import VirtualGrbl
from fabkit.gcode.machine import load_machine


def program(n: int) -> str:
    lines = ["G21 G90 G17 G94", "G1 F3000"]
    lines += [
        f"X{10 + (k % 100) * 0.5:.3f} Y{10 + (k // 100) * 0.5:.3f}" for k in range(n)
    ]
    return "\n".join(lines) + "\n"


def payload(text: str) -> int:
    return sum(
        len(b) + 1 for b in (clean_block(line) for line in text.splitlines()) if b
    )


def send_response(client: GrblClient, text: str) -> float:
    t = time.perf_counter()
    for line in text.splitlines():
        block = clean_block(line)
        if block:
            replies = client.command(block)
            assert isinstance(replies[-1], Ok), replies
    return time.perf_counter() - t


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--lines", type=int, default=3000)
    ap.add_argument("--baud", type=int, default=115200)
    args = ap.parse_args()
    text = program(args.lines)
    n_bytes = payload(text)
    capacity = args.baud / 10
    machine = load_machine("generic-router-800")
    rows = []
    for name in ("character counting", "send-response"):
        with VirtualGrbl(machine, speed="instant", baud=args.baud) as vg:
            with GrblClient(vg.port, args.baud, timeout_s=30.0) as client:
                if name == "character counting":
                    result = stream(client, text)
                    assert result.ok, result
                    seconds = result.elapsed_s
                else:
                    seconds = send_response(client, text)
            assert vg.overflows == 0
        rows.append((name, seconds))
    blocks = text.count("\n")
    print(
        f"{blocks} blocks, {n_bytes} bytes of payload, link {args.baud} baud = "
        f"{capacity:,.0f} bytes/s"
    )
    print(f"{'method':<20}{'seconds':>9}{'lines/s':>10}{'bytes/s':>10}{'of link':>9}")
    for name, seconds in rows:
        print(
            f"{name:<20}{seconds:>9.2f}{blocks / seconds:>10,.0f}"
            f"{n_bytes / seconds:>10,.0f}{100 * n_bytes / seconds / capacity:>8.1f}%"
        )
    share = n_bytes / rows[0][1] / capacity
    print(
        f"goal: character counting >= 95 % of the link: {'met' if share >= 0.95 else 'NOT met'}"
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
