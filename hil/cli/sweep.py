"""`cartpole-hil sweep SPEC.toml [--scheduler ADDRESS [--tls-ca F --tls-cert F --tls-key F]] [--workers N] [--out DIR]
[--resume]`."""
from __future__ import annotations

import argparse
import datetime as _dt
from pathlib import Path

from hil.errors import ConfigError


def add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("spec", type=Path, help="the sweep spec (TOML: scenario, seeds, [set], [grid], [sample])")
    p.add_argument("--scheduler", default=None, metavar="ADDRESS",
                   help="run on an existing Dask cluster (tls://host:8786 with the three --tls files; tcp:// lets "
                        "anyone who reaches the port run code on the workers); default: a local cluster")
    p.add_argument("--tls-ca", type=Path, default=None, metavar="FILE",
                   help="PEM: the CA that signed the tls:// cluster's certificates")
    p.add_argument("--tls-cert", type=Path, default=None, metavar="FILE", help="PEM: this client's certificate")
    p.add_argument("--tls-key", type=Path, default=None, metavar="FILE",
                   help="PEM: this client's private key (readable by its owner only)")
    p.add_argument("--workers", type=int, default=None, metavar="N",
                   help="worker processes of the local cluster (default: one per core)")
    p.add_argument("--out", type=Path, default=None, help="output folder (default logs/sweep-<timestamp>/)")
    p.add_argument("--resume", action="store_true", help="run only the rows missing from --out's results.csv")
    p.add_argument("--quiet", action="store_true", help="no progress bar")


def run(args: argparse.Namespace) -> int:
    # here, not at the top: hil.cli.main reads this module's arguments for `cartpole-hil sweep --help`, and
    # hil.batch brings Dask, pyarrow, scipy and matplotlib (seconds to import)
    from hil.batch.engine import TlsFiles
    from hil.batch.spec import load_spec
    from hil.batch.sweep import run_sweep

    if args.resume and args.out is None:
        raise ConfigError("--resume needs --out DIR (the folder of the sweep to complete)")
    given = [args.tls_ca, args.tls_cert, args.tls_key]
    if any(given) and not all(given):
        missing = [n for n, v in zip(("--tls-ca", "--tls-cert", "--tls-key"), given) if v is None]
        raise ConfigError(f"{', '.join(missing)} missing: a tls:// scheduler needs all three TLS files")
    tls = TlsFiles(args.tls_ca, args.tls_cert, args.tls_key) if all(given) else None
    spec = load_spec(args.spec)
    out = args.out or Path("logs") / _dt.datetime.now().strftime("sweep-%Y%m%d-%H%M%S")
    res = run_sweep(spec, out, scheduler=args.scheduler, workers=args.workers, resume=args.resume,
                    progress=not args.quiet, tls=tls)
    stable = sum(bool(v) for v in res.table.column("stabilized").to_pylist())
    print(f"{res.table.num_rows} of {res.total} runs ({res.ran if not res.interrupted else 'some'} run now, "
          f"{res.skipped} already done): {stable} stabilised, {res.failed} failed")
    print(f"wrote {out}")
    return 130 if res.interrupted else 0
