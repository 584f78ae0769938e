"""``lgssm demo``: the whole pipeline on the pendulum, from simulator to report (:mod:`lgssm_ppl.demo`)."""
from __future__ import annotations

import argparse
import json
from pathlib import Path

from lgssm_ppl.demo import FULL, QUICK, headline_table, run_demo
from lgssm_ppl.report import print_table


def run(args: argparse.Namespace) -> int:
    result = run_demo(args.out, QUICK if args.quick else FULL, seed=args.seed)
    print_table(headline_table(result))
    out = Path(result["out_dir"])
    print(f"\ndemo finished in {result['seconds']:.0f} s; report: {out / 'report.md'}")
    print(f"figures: {out / 'figures'} (e.g. {out / 'figures' / 'prediction_strip.png'})")
    print(json.dumps({"out_dir": str(out)}))
    return 0


def add_cli(subparsers) -> None:
    p = subparsers.add_parser(
        "demo", help="collect, train, calibrate α, predict with/without α, write logs, plots and a report",
        description="The whole pipeline on the pendulum in about 4 minutes on 2 CPU cores, most of "
                    "it training 3000 steps (--quick: about 2 minutes), writing MCAP logs, figures "
                    "and report.md under logs/demo-<time>/.",
    )
    p.add_argument("--out", default=None, metavar="DIR", help="run folder (default logs/demo-<time>)")
    p.add_argument("--quick", action="store_true",
                   help="CI-sized run, about 2 minutes on 2 cores; it trains for 35 s, so its "
                        "numbers follow the machine's speed")
    p.add_argument("--seed", type=int, default=0, help="seed of the held-out episodes and corruptions")
    p.set_defaults(func=run)
