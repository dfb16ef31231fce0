"""`ssl-lanes` command line: one entry point, one subcommand per pipeline stage.

Defaults come from `params.yaml` (the file DVC tracks); flags override them for one-off runs.
Errors of the project's own types are printed as one line and exit non-zero.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import sys
import typing
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path

from .errors import ConfigError, SSLLanesError
from .files import atomic_write_json
from .params import Device, Params, SynthFormat, SynthProfileName, load_params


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
        data_format=args.format or p.format,
    )
    print(json.dumps(asdict(summary), indent=2))
    return 0


def _cmd_validate(args: argparse.Namespace, params: Params) -> int:
    from .pipeline.validate import main_validate

    return main_validate(args.root or params.data.root, params.data.format)


def _cmd_preprocess(args: argparse.Namespace, params: Params) -> int:
    from .pipeline.preprocess.stage import preprocess_split

    p = params.preprocess
    if args.out:
        p = dataclasses.replace(p, out=args.out)
    root = args.root or params.data.root
    for split in args.split:
        report = preprocess_split(root, split, p, workers=args.workers,
                                  data_format=params.data.format)
        metrics = report.metrics()
        print(f"preprocess {split}: {json.dumps(metrics)}")
        if report.skipped:
            print(f"preprocess {split}: skipped {len(report.skipped)} sequence(s), listed in "
                  f"{Path(p.out) / split / 'report.json'}")
        if args.metrics:
            atomic_write_json(Path(args.metrics) / f"{split}.json", metrics)
    return 0


def _cmd_maneuvers(args: argparse.Namespace, params: Params) -> int:
    from .pipeline.maneuvers.stage import run_maneuvers, summary

    metrics = run_maneuvers(
        shards_dir=args.shards or params.preprocess.out,
        out_dir=args.out or params.maneuver_labels.out,
        dataset_root=args.root or params.data.root,
        params=params.maneuver_labels,
    )
    short = summary(metrics)
    if args.metrics:
        atomic_write_json(args.metrics, short)
    if args.report:
        atomic_write_json(args.report, metrics)
    for split in ("train", "val"):
        if f"{split}_agreement" in short:
            print(f"maneuvers {split}: agreement with synthetic ground truth "
                  f"{short[f'{split}_agreement']:.4f} "
                  f"(majority class {short[f'{split}_majority_baseline']:.4f})")
    return 0


def _cmd_pretrain(args: argparse.Namespace, params: Params) -> int:
    from .train.pretrain import run_pretraining

    path = run_pretraining(params, shards_dir=params.preprocess.out,
                           labels_dir=params.maneuver_labels.out, results_dir=args.results,
                           max_steps=args.max_steps)
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"pretrain: {path} ({params.pretrain.steps} steps)")
    return 0


def _cmd_train(args: argparse.Namespace, params: Params) -> int:
    from .train.trainer import run_training

    summary = run_training(params, shards_dir=params.preprocess.out,
                           labels_dir=params.maneuver_labels.out, results_dir=args.results,
                           max_steps=args.max_steps,
                           init_map_from=Path(params.pretrain.out) / "model.pt")
    if int(os.environ.get("RANK", "0")) == 0:
        print(f"train: {json.dumps(asdict(summary))}")
    return 0


def _cmd_evaluate(args: argparse.Namespace, params: Params) -> int:
    from .train.evaluate import run_evaluate
    from .train.trainer import pick_device

    model = args.model or str(Path(params.train.out) / "model.pt")
    result = run_evaluate(model, Path(params.preprocess.out) / "val", params.evaluate,
                          device=pick_device(args.device), labels_dir=params.maneuver_labels.out)
    print(f"evaluate: {json.dumps(result.metrics)}")
    return 0


def _cmd_table(args: argparse.Namespace, params: Params) -> int:
    from . import tables

    if args.table_command == "list":
        print(tables.describe(tables.list_specs(args.tables)), end="")
        return 0
    spec = tables.find_spec(args.name, args.tables)
    if args.rows is not None:
        spec = tables.select_rows(spec, [n.strip() for n in args.rows.split(",") if n.strip()])
    if args.table_command == "run":
        return tables.run_table(spec, args.seeds, args.set or [], args.jobs,
                                records=args.records)
    if args.format == "png" and not args.output:
        raise ConfigError("table show --format png needs -o FILE.png")
    exps = None
    if args.records is not None:
        from . import table_records

        if args.from_json is not None or args.rev is not None:
            raise ConfigError("table show: --records renders from the file alone (no --from-json "
                              "or --rev)")
        if not Path(args.records).is_file():
            raise ConfigError(f"{args.records}: no such records file")
        exps = table_records.as_experiments(table_records.read_records(args.records))
        doc = None
    else:
        doc = (tables.read_exp_show_file(args.from_json) if args.from_json is not None else
               tables.dvc_exp_show(rev=args.rev))
    if args.format == "png":
        from .files import atomic_write_bytes
        from .table_plot import render_png

        atomic_write_bytes(args.output, render_png(tables.table_result(spec, doc, args.seeds,
                                                                       exps)))
        return 0
    text = tables.render_table(spec, doc, args.format, args.seeds, exps)
    if args.output:
        from .files import atomic_write_bytes

        atomic_write_bytes(args.output, text.encode())
    else:
        print(text, end="")
    return 0


def _cmd_curve(args: argparse.Namespace, params: Params) -> int:
    from .files import atomic_write_bytes
    from .train import curve

    if args.curve_command == "run":
        try:
            steps = [int(x) for x in args.steps.split(",")]
            seeds = [int(x) for x in args.seeds.split(",")]
        except ValueError:
            raise ConfigError("curve run: --steps and --seeds are comma-separated integers, "
                              f"got {args.steps!r} and {args.seeds!r}") from None
        curve.run_curve(params, params.preprocess.out, params.maneuver_labels.out, steps, seeds,
                        args.work, args.records)
        return 0
    header, points = curve.read_records(args.records)
    if args.format == "png":
        if not args.output:
            raise ConfigError("curve show --format png needs -o FILE")
        atomic_write_bytes(args.output, curve.render_png(header, points))
        return 0
    text = (curve.render_md(header, points) if args.format == "md"
            else curve.render_csv(points))
    if args.output:
        atomic_write_bytes(args.output, text.encode())
    else:
        sys.stdout.write(text)
    return 0


def _cmd_submit(args: argparse.Namespace, params: Params) -> int:
    from .train.submission import run_submission
    from .train.trainer import pick_device

    model = args.model or str(Path(params.train.out) / "model.pt")
    shards = Path(params.preprocess.out) / args.split
    path = run_submission(model, shards, args.out, args.batch_size, pick_device(args.device))
    print(f"submit: {path} ({shards})")
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="ssl-lanes", description=__doc__.splitlines()[0])
    parser.add_argument("--params", default="params.yaml",
                        help="parameter file with the defaults (default: ./params.yaml)")
    sub = parser.add_subparsers(dest="command", required=True)

    synth = sub.add_parser("synth", help="write the synthetic two-city dataset (Argoverse layout)")
    synth.add_argument("--profile", choices=typing.get_args(SynthProfileName))
    synth.add_argument("--format", choices=typing.get_args(SynthFormat),
                       help="on-disk layout (default: params synth.format)")
    synth.add_argument("--seed", type=int)
    synth.add_argument("--out", help="dataset root to (re)create")
    for split in ("train", "val", "test"):
        synth.add_argument(f"--{split}", type=int, metavar="N", help=f"{split} sequences")
    synth.add_argument("--workers", type=int, help="processes (default: all cores)")
    synth.set_defaults(func=_cmd_synth)

    pre = sub.add_parser("preprocess", help="raw sequences of a split → Parquet shards")
    pre.add_argument("--split", nargs="+", default=["train", "val", "test"],
                     choices=["train", "val", "test"])
    pre.add_argument("--root", help="dataset root (default: params data.root)")
    pre.add_argument("--out", help="shard folder (default: params preprocess.out)")
    pre.add_argument("--workers", type=int, help="processes (default: params, 0 = all cores)")
    pre.add_argument("--metrics", help="folder for <split>.json timing metrics")
    pre.set_defaults(func=_cmd_preprocess)

    man = sub.add_parser("maneuvers", help="constrained k-means maneuver labels for every split")
    man.add_argument("--shards", help="shard folder (default: params preprocess.out)")
    man.add_argument("--out", help="label folder (default: params maneuver_labels.out)")
    man.add_argument("--root", help="dataset root, for synthetic ground truth (default: data.root)")
    man.add_argument("--metrics", help="summary metrics JSON (agreement, timings)")
    man.add_argument("--report", help="full report JSON (counts, confusion matrices, params)")
    man.set_defaults(func=_cmd_maneuvers)

    pt = sub.add_parser("pretrain", help="the lane-masking model that initialises the map "
                        "encoder when train.init_map is pretrain")
    pt.add_argument("--results", default="results/pretrain", help="DVCLive folder")
    pt.add_argument("--max-steps", type=int, help="stop after this many steps (smoke tests)")
    pt.set_defaults(func=_cmd_pretrain)

    tr = sub.add_parser("train", help="train the baseline + params' pretext task from the shards")
    tr.add_argument("--results", default="results/train", help="DVCLive folder")
    tr.add_argument("--max-steps", type=int, help="stop after this many steps (smoke tests)")
    tr.set_defaults(func=_cmd_train)

    ev = sub.add_parser("evaluate", help="Argoverse metrics of the exported model on val")
    ev.add_argument("--model", help="exported model (default: <train.out>/model.pt)")
    ev.add_argument("--device", default="auto", choices=typing.get_args(Device))
    ev.set_defaults(func=_cmd_evaluate)

    sm = sub.add_parser("submit", help="Argoverse 2 submission parquet of a split's forecasts")
    sm.add_argument("--model", help="exported model (default: <train.out>/model.pt)")
    sm.add_argument("--split", default="test", choices=["train", "val", "test"],
                    help="shard split to forecast (default: test)")
    sm.add_argument("--out", default="results/submission.parquet", help="submission file")
    sm.add_argument("--batch-size", type=int, default=32)
    sm.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    sm.set_defaults(func=_cmd_submit)

    validate = sub.add_parser("validate", help="check a dataset root (Argoverse v1 or 2)")
    validate.add_argument("root", nargs="?", help="dataset root (default: params data.root)")
    validate.set_defaults(func=_cmd_validate, exit_at_once=True)

    table = sub.add_parser("table", help="the paper's tables (tables/*.yaml) as DVC experiments")
    table.add_argument("--tables", default="tables", help="spec folder (default: ./tables)")
    tsub = table.add_subparsers(dest="table_command", required=True)
    tsub.add_parser("list", help="table names, row counts and descriptions")
    trun = tsub.add_parser("run", help="run every row x seed as a DVC experiment")
    tshow = tsub.add_parser("show", help="mean ± std per row, paper numbers, paired Δ")
    for p in (trun, tshow):
        p.add_argument("name", help="table name (tables/NAME.yaml)")
        p.add_argument("--rows", metavar="ROW[,ROW...]",
                       help="only these rows (and the rows their Δ is measured against)")
    trun.add_argument("--seeds", type=int, default=3, help="train.seed 0..N-1 (default 3)")
    trun.add_argument("-S", "--set", action="append", metavar="KEY=VALUE",
                      help="param override applied to every row (repeatable)")
    trun.add_argument("--jobs", type=int, default=1,
                      help="experiments at a time (> 1: through the DVC queue)")
    tshow.add_argument("--format", choices=["md", "csv", "png", "latex"], default="md",
                       help="png: a forest plot of the paired differences (needs -o); latex: a "
                       "booktabs table")
    for p in (trun, tshow):
        p.add_argument("--records", metavar="FILE",
                       help="records file: run skips and appends to it; show renders from it "
                       "alone")
    tshow.add_argument("--seeds", type=int, help="expect train.seed 0..N-1 (default: seen)")
    tshow.add_argument("--rev", help="the experiments of this commit (default: HEAD's)")
    tshow.add_argument("--from-json", help="a saved `dvc exp show --json` document")
    tshow.add_argument("-o", "--output", help="write here (atomically) instead of stdout")
    table.set_defaults(func=_cmd_table)

    curve = sub.add_parser("curve", help="learning curve: val metrics against schedule length")
    csub = curve.add_subparsers(dest="curve_command", required=True)
    crun = csub.add_parser("run", help="train + evaluate each seed x schedule not yet recorded")
    crun.add_argument("--steps", default="250,500,1000,2000,4000",
                      help="schedule lengths (default 250,500,1000,2000,4000)")
    crun.add_argument("--seeds", default="0,1,2", help="train.seed values (default 0,1,2)")
    crun.add_argument("--work", default="data/curve", help="runs and checkpoints (resumable)")
    crun.add_argument("--records", default="results/curve.json", help="records file")
    cshow = csub.add_parser("show", help="render a records file")
    cshow.add_argument("--records", default="results/curve.json", help="records file")
    cshow.add_argument("--format", choices=["md", "csv", "png"], default="md")
    cshow.add_argument("-o", "--output", help="write here (atomically) instead of stdout")
    curve.set_defaults(func=_cmd_curve)
    return parser


def _dispatch(args: argparse.Namespace) -> int:
    try:
        return args.func(args, load_params(args.params))
    except SSLLanesError as exc:
        print(f"ssl-lanes {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"ssl-lanes {args.command}: interrupted", file=sys.stderr)
        return 130


def main(argv: Sequence[str] | None = None) -> int:
    """Run one command; its exit code (errors of the project's types: one line, 2)."""
    return _dispatch(build_parser().parse_args(argv))


def run(argv: Sequence[str] | None = None) -> typing.NoReturn:
    """The `ssl-lanes` program: `main`, then end the process with the command's exit code.

    `validate` ends it with `os._exit` once stdout and stderr are flushed. Its readers leave
    pyarrow's native threads running (the signal-receiving thread that pyarrow's CSV reader
    starts, the jemalloc and thread-pool workers), and a normal interpreter exit runs libarrow's
    C++ static destructors while they are alive: now and then that ends in `std::terminate`
    (`terminate called without an active exception`, SIGABRT, exit -6 instead of 1;
    apache/arrow#34314). `validate` writes nothing and starts no child process, so there is
    nothing left to finalize once its report is printed; skipping the teardown skips the race.
    """
    args = build_parser().parse_args(argv)
    code = _dispatch(args)
    if not getattr(args, "exit_at_once", False):
        sys.exit(code)
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except (OSError, ValueError):  # a closed pipe: nothing more can be said
            code = code or 1
    os._exit(code)


if __name__ == "__main__":
    run()
