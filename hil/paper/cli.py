"""`cartpole-hil paper [--out DIR] [--quick]`: reproduce the paper's tables and figures and write report.md."""
from __future__ import annotations

import argparse
import time
from pathlib import Path

from hil.errors import ConfigError


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--out", type=Path, default=None,
                        help="output folder (default logs/paper-<timestamp>/)")
    parser.add_argument("--quick", action="store_true",
                        help="shorter runs and coarser stability sweeps (for tests; rougher numbers)")
    parser.add_argument("--workers", type=int, default=2, help="worker processes of the Dask local cluster (default 2)")
    parser.add_argument("--no-progress", dest="progress", action="store_false", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    if args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    # here, not at the top: it imports the rig, Dask, matplotlib and the design (seconds) that --help does not need
    from hil.paper.reproduce import reproduce

    out = args.out or Path("logs") / time.strftime("paper-%Y%m%d-%H%M%S")
    results = reproduce(out, quick=args.quick, workers=args.workers, progress=args.progress)
    confirmed = sum(c["verdicts"]["paper"] == "confirmed" for c in results["claims"])
    print(f"{len(results['claims'])} claims, {confirmed} confirmed under condition 1; conditions 1 and 2 "
          f"{'agree' if results['agreement']['agree'] else 'DISAGREE'}; "
          f"{results['settings']['wall_time_s']:.0f} s")
    print(out / "report.md")
    return 0
