#!/usr/bin/env python3
"""What calling a Python segmenter costs, the function's own time aside.

  python3 plugins/python/bench/call_overhead.py [--runs 7] [--work DIR]

Simulates the benchmark sweep (pipelines/scenes/bench-heavy-truck-25s.yaml) turned at
5.2 deg/s instead of 7.2 (865 telegrams, about 500,000 points after deskew), then runs
overhead.yaml on it `--runs` times per isolation (in_process, process) and function
(timed.py's `segment`, which only makes the labels, and `segment_copying`, which copies every
column first). Per run: the `segment` stage's wall time from report.json minus the function's
own time (time.perf_counter inside it); printed: the median over the runs, and the load
average. Uses target/release/bedscan and the python plugin next to it (BEDSCAN_BIN,
BEDSCAN_PLUGIN_PATH override; docs/python.md builds them).
"""
import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

HERE = Path(__file__).resolve().parent
REPO = HERE.parents[2]
BEDSCAN = Path(os.environ.get("BEDSCAN_BIN", REPO / "target" / "release" / "bedscan"))
PLUGIN_DIR = os.environ.get("BEDSCAN_PLUGIN_PATH", str(BEDSCAN.parent))


def bedscan(*args):
    result = subprocess.run([str(BEDSCAN), *map(str, args)], capture_output=True, text=True,
                            env=dict(os.environ, BEDSCAN_PLUGIN_PATH=PLUGIN_DIR))
    if result.returncode != 0:
        sys.exit("bedscan %s failed:\n%s" % (" ".join(map(str, args)), result.stderr))
    return result.stdout


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=7)
    parser.add_argument("--work", type=Path, help="keep the sweep and reports here")
    args = parser.parse_args()
    temp = None if args.work else tempfile.TemporaryDirectory(prefix="bedscan-python-bench-")
    work = args.work or Path(temp.name)
    sweep = work / "sweep"
    if not (sweep / "capture.cola").is_file():
        text = (REPO / "pipelines" / "scenes" / "bench-heavy-truck-25s.yaml").read_text()
        if "  rate_deg_s: 7.2\n" not in text:
            sys.exit("bench-heavy-truck-25s.yaml no longer turns at 7.2 deg/s: update this script")
        work.mkdir(parents=True, exist_ok=True)
        scene = work / "bench-heavy-truck-500k.yaml"
        scene.write_text(text.replace("  rate_deg_s: 7.2\n", "  rate_deg_s: 5.2\n", 1))
        bedscan("simulate", scene, "--out", sweep)
    print("load average before: %.2f %.2f %.2f" % os.getloadavg())
    print("isolation\tfunction\tpoints\tstage ms\tfunction ms\toverhead ms")
    for isolation in ("in_process", "process"):
        for function in ("segment", "segment_copying"):
            timing = work / ("timing-%s-%s.txt" % (isolation, function))
            timing.unlink(missing_ok=True)
            stage_s = []
            for run in range(args.runs):
                out = work / "out"
                bedscan("run", HERE / "overhead.yaml", "--set", "capture=%s" % (sweep / "capture.cola"),
                        "--set", "isolation=" + isolation, "--set", "function=" + function,
                        "--set", "timing_file=%s" % timing, "--out", out)
                report = json.loads((out / "report.json").read_text())
                stage = next(s for s in report["stages"] if s["id"] == "segment")
                stage_s.append(stage["wall_s"])
                points = stage["points_in"]
            own_s = [float(line) for line in timing.read_text().split()]
            if len(own_s) != args.runs:
                sys.exit("%s: %d timings for %d runs" % (timing, len(own_s), args.runs))
            overhead = [s - o for s, o in zip(stage_s, own_s)]
            print("%s\t%s\t%d\t%.1f\t%.1f\t%.1f" % (
                isolation, function, points, 1e3 * statistics.median(stage_s),
                1e3 * statistics.median(own_s), 1e3 * statistics.median(overhead)), flush=True)
    print("load average after: %.2f %.2f %.2f" % os.getloadavg())


if __name__ == "__main__":
    main()
