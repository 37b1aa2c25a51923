"""Run every benchmark: ``python -m bench [--quick] [--json FILE]``; one JSON object per line."""

from __future__ import annotations

import argparse
import importlib
import json
import sys

MODULES = [
    "bench.bench_solver",
    "bench.bench_estimation",
    "bench.bench_codec",
    "bench.bench_transport",
    "bench.bench_simulate",
    "bench.bench_radar",
    "bench.bench_scale",
    "bench.bench_tree",
    "bench.bench_run",
    "bench.bench_tick",
    "bench.bench_seal",
    "bench.bench_scale_run",
    "bench.bench_capacity",
    "bench.bench_cold_start",
]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m bench", description=__doc__)
    p.add_argument("--quick", action="store_true", help="fewer repetitions")
    p.add_argument("--json", help="also append the lines to this file")
    p.add_argument("--only", action="append", help="run only these modules (e.g. bench_solver)")
    args = p.parse_args(argv)
    out = open(args.json, "a") if args.json else None  # noqa: SIM115 - closed in the finally below
    try:
        for name in MODULES:
            if args.only and name.split(".")[-1] not in args.only:
                continue
            for line in importlib.import_module(name).run(args.quick):
                text = json.dumps(line)
                print(text, flush=True)
                if out:
                    out.write(text + "\n")
    finally:
        if out:
            out.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
