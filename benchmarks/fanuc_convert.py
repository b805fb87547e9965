"""Fanuc RLDS -> LeRobotDataset conversion speed and peak memory, on generated inputs of 10 and 50 episodes.

    PYTHONPATH=. .venv/bin/python benchmarks/fanuc_convert.py [--steps 60] [--video true]

Inputs are written in the release's layout (its features.json and dataset_info.json, TFRecord shards of
flattened Examples with 224x224 PNG main and wrist images). Each conversion runs in a fresh process, so its
peak resident memory is its own. The converter streams one episode at a time: peak memory must not grow with
the number of episodes (compare the two rows).
"""

from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path


def _child(src: str, out: str, video: bool) -> None:
    from lerobot_tfd.datasets.fanuc import FanucConfig, convert

    t = time.perf_counter()
    _, report = convert(FanucConfig(src=src, root=out, video=video))
    seconds = time.perf_counter() - t
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    print(
        "RESULT",
        json.dumps(
            {"episodes": report.episodes, "frames": report.frames, "seconds": seconds, "peak_mib": peak}
        ),
    )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--steps", type=int, default=60, help="steps per generated episode")
    parser.add_argument("--episodes", type=int, nargs="+", default=[10, 50])
    parser.add_argument("--video", default="true", choices=["true", "false"])
    args = parser.parse_args()
    from tests.fanuc_fixtures import write_builder

    work = Path(tempfile.mkdtemp(prefix="fanuc_bench_"))
    print(f"{args.steps} steps per episode, 2 cameras 224x224, video={args.video}")
    print(f"{'episodes':>9}{'frames':>8}{'seconds':>9}{'frames/s':>10}{'peak MiB':>10}")
    rows = []
    for n in args.episodes:
        src = write_builder(work / f"src_{n}", episodes=n, steps=args.steps, shards=4)
        code = (
            f"import benchmarks.fanuc_convert as b; b._child({str(src)!r}, {str(work / f'out_{n}')!r}, "
            f"{args.video == 'true'})"
        )
        out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
        line = [ln for ln in out.stdout.splitlines() if ln.startswith("RESULT")]
        if not line:
            raise RuntimeError(out.stderr[-3000:])
        r = json.loads(line[-1][7:])
        rows.append(r)
        print(
            f"{r['episodes']:>9}{r['frames']:>8}{r['seconds']:>9.1f}{r['frames'] / r['seconds']:>10.1f}"
            f"{r['peak_mib']:>10.0f}"
        )
    growth = rows[-1]["peak_mib"] / rows[0]["peak_mib"]
    print(
        f"peak memory {rows[-1]['episodes']} vs {rows[0]['episodes']} episodes: x{growth:.2f} "
        f"({'flat' if growth < 1.15 else 'GROWS'}; the input grew "
        f"x{rows[-1]['episodes'] / rows[0]['episodes']:.0f})"
    )


if __name__ == "__main__":
    main()
