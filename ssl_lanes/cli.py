"""`ssl-lanes` command line: one entry point, one subcommand per pipeline stage.

Defaults come from `params.yaml` (the file DVC tracks); flags override them for one-off runs.
Errors of the project's own types are printed as one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import asdict

from .errors import SSLLanesError
from .params import Params, load_params


def _cmd_synth(args: argparse.Namespace, params: Params) -> int:
    from .pipeline.synth.dataset import generate_dataset

    p = params.synth
    counts = {"train": args.train if args.train is not None else p.train,
              "val": args.val if args.val is not None else p.val,
              "test": args.test if args.test is not None else p.test}
    summary = generate_dataset(
        out=args.out or p.out,
        profile=args.profile or p.profile,
        seed=args.seed if args.seed is not None else p.seed,
        counts=counts,
        workers=args.workers,
    )
    print(json.dumps(asdict(summary), indent=2))
    return 0


def _cmd_validate(args: argparse.Namespace, params: Params) -> int:
    from .pipeline.validate import main_validate

    return main_validate(args.root or params.data.root)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ssl-lanes", description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml",
                        help="parameter file with the defaults (default: ./params.yaml)")
    sub = parser.add_subparsers(dest="command", required=True)

    synth = sub.add_parser("synth", help="write the synthetic two-city dataset (Argoverse layout)")
    synth.add_argument("--profile", choices=["tiny", "default", "dense"])
    synth.add_argument("--seed", type=int)
    synth.add_argument("--out", help="dataset root to (re)create")
    for split in ("train", "val", "test"):
        synth.add_argument(f"--{split}", type=int, metavar="N", help=f"{split} sequences")
    synth.add_argument("--workers", type=int, help="processes (default: all cores)")
    synth.set_defaults(func=_cmd_synth)

    validate = sub.add_parser("validate", help="check an Argoverse v1 dataset root")
    validate.add_argument("root", nargs="?", help="dataset root (default: params data.root)")
    validate.set_defaults(func=_cmd_validate)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    try:
        return args.func(args, load_params(args.params))
    except SSLLanesError as exc:
        print(f"ssl-lanes {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ssl-lanes {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
