"""``casa ablate``: reproduce the paper's ablation tables (rows are flag sets in configs/ablation/).

    casa ablate --list
    casa ablate --table components --data DIR [--recipe cpu] [--max-num-iterations N] [--seeds 0,1] --output OUT
    casa ablate --table components --data DIR --set pipeline.model.saua.lambda-base=1.0 --output OUT
    casa ablate --table components --data DIR --output OUT -- --pipeline.model.saua.eta 2.0
    casa ablate --table components --data DIR --output OUT --row Baseline --curve-every 500

Each row x seed: ``casa train`` (subprocess), ``casa extract-mesh``, ``casa eval`` (ScanNet protocol,
frustum-depth culling, region-aware F-scores). Writes OUT/<table>.md and .csv (mean ± std over
seeds, the commands, the machine). Rerunning keeps every result (a mesh evaluated, or a field with
no surface: F = 0) whose flags are unchanged; rows of any table that are the same experiment share
one run; a killed training resumes from its newest checkpoint; failed rows are retried and reported
as failed if they fail again; a finished row whose flags changed runs again (its earlier result is
moved to seedN.replaced-K). Extra flags
(--set KEY=VALUE, repeatable, or ns-train flags after --) apply to every row: a study at another
lambda_base or budget needs no new table file. Every row reports its time-averaged prior mass M
(and M relative to the static-threshold Baseline). SAUA rows need the uncertainty caches: made here with
`casa precompute --kappa synthetic` for `casa synth` data, otherwise run `casa precompute` first.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("ablate", help="reproduce the paper's ablation tables (configs/ablation/)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--list", action="store_true", help="print every table's rows and their flags, then exit")
    from casa_plugin.experiments.ablation_tables import TABLES  # standard library and the recipes only

    p.add_argument("--table", default="all", help=f"{', '.join(TABLES)} or all (default: all)")
    p.add_argument("--data", type=Path, help="dataset (sdfstudio layout with gt_mesh.ply)")
    p.add_argument("--recipe", default="cpu", help="training recipe from configs/ (default: %(default)s)")
    p.add_argument("--max-num-iterations", type=int, default=None, help="override the recipe's iterations")
    p.add_argument("--seeds", default="0", help="comma-separated seeds (default: %(default)s)")
    p.add_argument("--resolution", type=int, default=None,
                   help="marching-cubes grid (default: the recipe's mesh_resolution, else 256)")
    p.add_argument("--output", type=Path, default=Path("ablation"), help="output folder (default: %(default)s)")
    p.add_argument("--set", dest="set_flags", action="append", default=[], metavar="KEY=VALUE",
                   help="an ns-train flag for every row, e.g. pipeline.model.saua.lambda-base=1.0 (repeatable)")
    p.add_argument("--row", dest="rows", action="append", default=None, metavar="NAME",
                   help="run only this row (repeatable; run in the order given; the table keeps the other rows' "
                        "earlier results)")
    p.add_argument("--curve-every", type=int, default=None, metavar="N",
                   help="also mesh and evaluate every N-th step's checkpoint: OUT/<table>_curve.csv and .png "
                        "(F-score, high-frequency F, thin-part recall against iterations)")
    p.add_argument("--wait", action="store_true",
                   help="when another casa ablate holds --output, wait for it instead of refusing")
    p.add_argument("--report-only", action="store_true",
                   help="train nothing: write the tables from the results already in --output (each row's "
                        "status.json), e.g. while another casa ablate still trains there")
    p.add_argument("--jobs", type=int, default=1, metavar="N",
                   help="run N row x seed trainings at once on this machine, each with cores / N OpenMP threads "
                        "(default: %(default)s)")
    s = p.add_argument_group("SLURM (through submitit: pip install 'casa-sdf[slurm]')")
    s.add_argument("--executor", choices=["local", "slurm"], default="local",
                   help="'slurm': every row x seed is one SLURM job (default: %(default)s, this machine)")
    s.add_argument("--slurm-partition", default=None, help="the jobs' partition")
    s.add_argument("--gpus-per-job", type=int, default=1, help="GPUs per job (default: %(default)s)")
    s.add_argument("--cpus-per-job", type=int, default=8, help="CPUs per job (default: %(default)s)")
    s.add_argument("--time", type=int, default=24 * 60, metavar="MIN", help="time limit per job, minutes "
                   "(default: %(default)s); a job that hits it is resumed by the next casa ablate")
    s.add_argument("--mem-gb", type=int, default=None, help="memory per job, GB")
    s.add_argument("--no-wait", action="store_true",
                   help="submit what is ready and return; run the same command again to collect the results and "
                        "submit what depended on them")
    s.add_argument("--submitit-cluster", choices=["slurm", "local", "debug"], default="slurm",
                   help=argparse.SUPPRESS)  # submitit's local/debug executors: tests, a machine without SLURM
    p.add_argument("ns_train_args", nargs=argparse.REMAINDER, help="after '--': ns-train flags for every row")
    p.set_defaults(func=run)


def run(args) -> int:
    from casa_plugin.experiments.ablation import run_tables
    from casa_plugin.experiments.ablation_tables import TABLES, load_table, parse_set_flags, row_command_line
    from casa_plugin.cli import CasaError

    try:
        extra = parse_set_flags(args.set_flags)
    except ValueError as err:
        raise CasaError(str(err)) from err
    remainder = list(args.ns_train_args)
    extra += remainder[1:] if remainder[:1] == ["--"] else remainder

    names = list(TABLES) if args.table == "all" else [args.table]
    for name in names:
        if name not in TABLES:
            raise CasaError(f"unknown table '{name}'; available: {', '.join(TABLES)} or all")
    if args.rows and len(names) != 1:
        raise CasaError("--row selects rows of ONE table: add --table NAME")
    if args.list:
        for name in names:
            table = load_table(name)
            print(f"{name}: {table['caption']}")
            for row in table["rows"]:
                paper = row.get("paper")
                print(f"    {row['name']:36s} {row_command_line(row)}"
                      + (f" {' '.join(extra)}" if extra else "")
                      + (" [paper: " + ", ".join(f"{k} {v}" for k, v in paper.items()) + "]" if paper else ""))
        return 0
    if args.data is None or not (args.data / "meta_data.json").is_file() or not (args.data / "gt_mesh.ply").is_file():
        raise CasaError(f"--data must be a dataset with meta_data.json and gt_mesh.ply (got {args.data}); "
                        "make one with `casa synth --output DIR --preset room`")
    if args.curve_every is not None and args.curve_every < 1:
        raise CasaError(f"--curve-every must be a positive number of steps (e.g. 500), got {args.curve_every}")
    try:
        seeds = [int(s) for s in args.seeds.split(",") if s.strip()]
    except ValueError as err:
        raise CasaError(f"--seeds must be comma-separated integers, got '{args.seeds}'") from err
    from casa_plugin import exit_codes
    from casa_plugin.experiments.ablation import Interrupted
    from casa_plugin.experiments.ablation_jobs import SlurmSettings
    from casa_plugin.experiments.study import RunnerSettings, StudySettings

    if args.jobs < 1:
        raise CasaError(f"--jobs must be a positive number of runs at once, got {args.jobs}")
    slurm = None
    if args.executor == "slurm":
        slurm = SlurmSettings(partition=args.slurm_partition, gpus_per_job=args.gpus_per_job,
                              cpus_per_job=args.cpus_per_job, time_min=args.time, mem_gb=args.mem_gb,
                              wait=not args.no_wait, cluster=args.submitit_cluster,
                              poll_s=30.0 if args.submitit_cluster == "slurm" else 1.0)
    try:
        from casa_plugin.experiments.recipes import mesh_resolution

        try:
            resolution = args.resolution if args.resolution is not None else mesh_resolution(args.recipe)
        except ValueError as err:  # a recipe file's mesh_resolution that is not a grid size
            raise CasaError(f"{err}; fix configs/{args.recipe}.toml or pass --resolution N") from None
        study = StudySettings(data=args.data, out=args.output, recipe=args.recipe, iterations=args.max_num_iterations,
                              resolution=resolution, extra=tuple(extra), curve_every=args.curve_every)
        runner = RunnerSettings(jobs=args.jobs, slurm=slurm, wait=args.wait, report_only=args.report_only)
        written = run_tables(names, study, seeds, rows=args.rows, runner=runner)
    except KeyboardInterrupt as err:  # Ctrl-C / SIGINT / SIGTERM to this runner, or a row whose child was interrupted
        from casa_plugin.cli import interrupted_by
        from casa_plugin.experiments.output_lock import LOCK_FILE

        how = f" ({interrupted_by()})" if getattr(err, "signalled", True) else ""
        what = str(err) if isinstance(err, Interrupted) and str(err) else "no row was running"
        lock = args.output / LOCK_FILE
        released = "" if args.report_only or lock.exists() else f"; the output lock {lock} is released"
        again = "them" if len(getattr(err, "rows", ())) > 1 else "it"
        print(f"casa ablate: interrupted{how}: {what}{released}; run the same casa ablate command again to resume "
              f"{again} (a training continues from its newest checkpoint)", file=sys.stderr, flush=True)
        return exit_codes.INTERRUPTED
    except (RuntimeError, KeyError) as err:
        raise CasaError(str(err).strip("'\"")) from err
    for path in written:
        print(f"casa ablate: wrote {path} and {path.with_suffix('.png' if path.suffix == '.csv' else '.csv')}")
    return 0

