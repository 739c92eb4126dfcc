"""`cartpole-hil view DIR`: open a run's recording (with its blueprint) in the rerun viewer."""
from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
from pathlib import Path

from hil.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("path", type=Path, help="a run folder (with recording.rrd) or an .rrd file")
    p.add_argument("--print-command", action="store_true", help="print the viewer command instead of running it")


def viewer_command(path: Path) -> list[str]:
    rrd = path / "recording.rrd" if path.is_dir() else path
    if not rrd.is_file():
        raise ConfigError(f"no recording at '{rrd}' (give a run folder or an .rrd file)")
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        return [sys.executable, "-m", "rerun", str(rrd)]
    return [exe, str(rrd)]


def run(args: argparse.Namespace) -> int:
    cmd = viewer_command(args.path)
    if args.print_command:
        print(" ".join(cmd))
        return 0
    return subprocess.call(cmd)
