"""Cost of learning which joined part is in front (``run_sequence(overlap=...)``).

Runs the whole pipeline (I/O included, one torch thread) on the 16 development sequences
of ``decomposition.py`` with the overlap order on and off, interleaved in one process
(off, on, on, off per sequence) so that both see the same machine, and reports each
sequence's frames per second and the ratio of the means (on / off). The labels are the
only output that differs; the tracker's results are the same.

Writes ``experiments/out/bench_overlap.csv`` (``--out`` a folder for the runs and the CSV)
and prints one line per sequence and the ratio. ``--quick``: the 7 quick sequences.
"""

from __future__ import annotations

import argparse
import csv
import statistics
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
from decomposition import sequences  # noqa: E402

from torch_artseg.io import open_frames  # noqa: E402
from torch_artseg.pipeline import run_sequence, write_synthetic_frames  # noqa: E402


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default="experiments/out/bench_overlap")
    ap.add_argument("--quick", action="store_true")
    args = ap.parse_args(argv)
    torch.set_num_threads(1)
    root = Path(args.out)
    rows = []
    for name, seq in sequences(args.quick):
        frames = root / name / "frames"
        write_synthetic_frames(seq, frames)
        fps = {"off": [], "on": []}
        for mode in ("off", "on", "on", "off"):
            res = run_sequence(open_frames(frames), root / name / mode, overlap=mode == "on")
            fps[mode].append(res.frames_per_second)
        row = dict(sequence=name, fps_off=round(statistics.mean(fps["off"]), 2),
                   fps_on=round(statistics.mean(fps["on"]), 2))
        rows.append(row)
        print(f"{name}: {row['fps_off']} frames/s without, {row['fps_on']} with", flush=True)
    off = statistics.mean(r["fps_off"] for r in rows)
    on = statistics.mean(r["fps_on"] for r in rows)
    print(f"mean {off:.2f} -> {on:.2f} frames/s, ratio {on / off:.3f}")
    path = Path("experiments/out/bench_overlap.csv") if args.out == ap.get_default("out") \
        else root / "bench_overlap.csv"
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        w.writeheader()
        w.writerows(rows)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
