# SPDX-License-Identifier: Apache-2.0
"""The hottest SASS instructions of one kernel from Nsight Compute's source page, by warp-stall
samples: where a latency-bound kernel waits. Input: the CSV of

    ncu -i report.ncu-rep --page source --print-source sass --csv > sass.csv

(a report collected with --section SourceCounters). Prints the columns found, then the top N
instructions with their share of all samples and their stall/executed counts.

    python tools/ncu_sass_top.py sass.csv [N]
"""
import csv
import sys


def _num(s: str) -> float:
    try:
        return float(s.replace(",", ""))
    except ValueError:
        return 0.0


def main() -> None:
    path, top = sys.argv[1], int(sys.argv[2]) if len(sys.argv) > 2 else 40
    with open(path, newline="") as f:
        lines = [ln for ln in f if ln.startswith('"')]  # skip ==PROF== and other preamble
    rows = list(csv.reader(lines))
    if not rows:
        print(f"{path}: no CSV rows")
        return
    # The page may open with kernel-name rows: the header is the first row naming a source column.
    at = next((i for i, r in enumerate(rows) if any("Source" in c for c in r) and
               any("Sampling" in c for c in r)), 0)
    head, body = rows[at], [r for r in rows[at + 1:] if len(r) == len(rows[at])]
    print("columns:", " | ".join(head))
    pick = lambda *keys: next((i for i, h in enumerate(head) if all(k in h for k in keys)), None)  # noqa: E731
    src = pick("Source")
    stall = pick("Stall Sampling", "All") or pick("Sampling")
    execd = pick("Instructions Executed")
    if src is None or stall is None:
        print("no Source / stall-sampling column")
        return
    total = sum(_num(r[stall]) for r in body) or 1.0
    body.sort(key=lambda r: -_num(r[stall]))
    print(f"{len(body)} instructions, {total:.0f} stall samples")
    for r in body[:top]:
        ex = f" exec {r[execd]}" if execd is not None else ""
        print(f"{100 * _num(r[stall]) / total:5.1f}%  {r[0][:12]:12}  {r[src][:90]}{ex}")


if __name__ == "__main__":
    main()
