"""``casa train``: run ``ns-train`` for a casa method with a named recipe from ``configs/``.

    casa train --recipe cpu --data DIR --output-dir OUT [-- any other ns-train flags]
    casa train --resume OUT/<experiment>/<method>/<timestamp>
    casa train --recipe cpu --data DIR --output-dir OUT --overwrite   # replace the run OUT/... holds

is exactly ``ns-train casa-monosdf <recipe flags> --data DIR --output-dir OUT ...`` run
in-process (same config parsing, same trainer), with ``--vis tensorboard`` unless given.
The config written by nerfstudio (``OUT/<experiment>/<method>/<timestamp>/config.yml``) is
printed at the end; ``casa extract-mesh --load-config`` takes it.

``--resume RUN_DIR`` continues an interrupted run to its ORIGINAL last step from its newest
readable checkpoint: tau and the learning rate follow the original schedule
(``casa_plugin.ns.resume``). Plain ``ns-train ... --load-dir`` instead starts a new run that trains
max-num-iterations MORE steps (tau clips at 1, the LR schedule runs past its end).

``casa train`` owns its run folder while it trains (a lock with its PID and host): a second training into
the same folder is refused, and so is a new training into a folder that already holds a run, unless
``--resume`` continues that run or ``--overwrite`` replaces it. A refusal changes nothing on disk.

Every setting is checked when the config is built (:mod:`casa_plugin.ns.settings`), and the dataset is validated first (cameras, images, priors, pairs, paths): a bad one is refused with
one line and exit status 2 before nerfstudio prints its config. A non-finite loss or gradient
stops training with exit status 3 (``casa_plugin.ns.trainer``).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from casa_plugin.experiments.stages import METHODS, build_config, trainer_argv  # noqa: F401 (bench scripts)



def typed_command(args, extra) -> str:
    """The ``casa train`` command as the user typed it (the recipe named, not spelled out), for the run page."""
    import shlex

    words = ["casa", "train", "--method", args.method, "--recipe", args.recipe, "--data", str(args.data)]
    if args.output_dir != Path("outputs"):
        words += ["--output-dir", str(args.output_dir)]
    if args.experiment_name:
        words += ["--experiment-name", args.experiment_name]
    if args.timestamp != "run":
        words += ["--timestamp", args.timestamp]
    if args.allow_external_paths:
        words.append("--allow-external-paths")
        extra = extra[2:]  # the dataparser flag it stands for
    return shlex.join(words + (["--", *extra] if extra else []))

def add_parser(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a casa method with a named recipe (wraps ns-train)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--method", default=METHODS[0], choices=METHODS, help="registered method (default: %(default)s)")
    p.add_argument("--recipe", default="paper", help="recipe name in configs/ (default: %(default)s); see --list-recipes")
    p.add_argument("--list-recipes", action="store_true", help="print the recipes and their flags, then exit")
    p.add_argument("--help-casa", action="store_true",
                   help="print only CASA's own flags (CALADT, SAUA, guided rays) with defaults and meaning, then exit")
    p.add_argument("--resume", type=Path, default=None, metavar="RUN_DIR",
                   help="continue the run in RUN_DIR (its config.yml) to its original end; other options are ignored")
    p.add_argument("--data", type=Path, help="dataset root (sdfstudio layout, meta_data.json)")
    p.add_argument("--output-dir", type=Path, default=Path("outputs"), help="nerfstudio output dir (default: %(default)s)")
    p.add_argument("--experiment-name", default=None, help="experiment name (default: the data folder name)")
    p.add_argument("--timestamp", default="run", help="run folder name under OUT/<experiment>/<method>/ (default: %(default)s)")
    p.add_argument("--overwrite", action="store_true",
                   help="replace the run that the run folder already holds (its config, checkpoints and event files); "
                        "without it a folder that holds a run is refused")
    p.add_argument("--allow-external-paths", action="store_true",
                   help="accept dataset files outside --data (absolute or '..' paths in meta_data.json; listed)")
    p.add_argument("ns_train_args", nargs=argparse.REMAINDER, help="after '--': extra ns-train flags, override the recipe")
    p.set_defaults(func=run)


def validate_training_data(config) -> None:
    """The settings' check (every casa config's ``problem()``: a config read from a run folder was built without
    its ``__post_init__``) and the dataset check of :func:`casa_plugin.experiments.stages.validate_training_data`,
    as a CasaError."""
    from casa_plugin.cli import CasaError
    from casa_plugin.dataset.validate import DataFormatError
    from casa_plugin.experiments import stages
    from casa_plugin.ns.settings import config_problem

    problem = config_problem(config)
    if problem:
        raise CasaError(problem)
    try:
        stages.validate_training_data(config)
    except DataFormatError as err:
        raise CasaError(str(err)) from None


def run(args) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin.experiments.recipes import available_recipes, load_recipe, recipe_flags
    from casa_plugin.experiments.stages import train

    if args.help_casa:
        from casa_plugin.ns.settings import casa_settings_help

        print(casa_settings_help(), end="")
        return 0
    if args.list_recipes:
        for name in available_recipes():
            print(f"{name}: {load_recipe(name).get('description', '')}")
            print("    " + " ".join(recipe_flags(name)))
        return 0
    from casa_plugin.experiments.stages import RunFolderTaken, own_run_folder

    if args.resume is not None:
        from casa_plugin.ns.checkpoint import CheckpointError
        from casa_plugin.ns.run_reader import load_run_config
        from casa_plugin.ns.resume import resume_run

        try:
            validate_training_data(load_run_config(args.resume))
            with own_run_folder(args.resume, resume=True):
                trained = resume_run(args.resume)
        except (CheckpointError, RunFolderTaken) as err:
            raise CasaError(str(err)) from None
        if trained:
            print(f"casa train: trained {trained} more step(s) in {args.resume}", flush=True)
        return 0
    if args.recipe not in available_recipes():
        raise CasaError(f"unknown recipe '{args.recipe}'; available: {', '.join(available_recipes())}")
    if args.data is None or not (args.data / "meta_data.json").is_file():
        raise CasaError(f"--data must be a dataset folder with meta_data.json (got {args.data}); "
                        "make one with `casa synth --output DIR`")
    from casa_plugin.cli.outputs import writable_folder

    writable_folder(args.output_dir, "--output-dir")
    extra = list(args.ns_train_args)
    if extra and extra[0] == "--":
        extra = extra[1:]
    if args.allow_external_paths:
        extra = ["--pipeline.datamanager.dataparser.allow-external-paths", "True"] + extra
    argv = trainer_argv(args.method, args.recipe, args.data, args.output_dir, args.experiment_name,
                        args.timestamp, extra)
    from casa_plugin.experiments.recipes import flag_value, follow_budget

    derived = follow_budget(args.recipe, extra)
    if derived:
        print(f"casa train: the {args.recipe} recipe's settings that follow the step budget, for "
              f"--max-num-iterations {flag_value(extra, '--max-num-iterations')}: {' '.join(derived)} (set one "
              "after -- to choose it yourself)", flush=True)
    print(f"casa train: ns-train {args.method} {' '.join(argv)}", flush=True)
    from casa_plugin.ns.settings import SettingsError

    try:
        config = build_config(args.method, argv)
    except SettingsError as err:  # a setting out of its range: refused before anything is written
        raise CasaError(str(err)) from None
    # the whole dataset is checked here, before nerfstudio prints the config: a bad camera, image
    # or prior is one line (and exit status 2), not a traceback after the config dump
    validate_training_data(config)
    from casa_plugin.experiments.config_diff import write_command_file
    from casa_plugin.ns.method_configs import method_trainer_config

    try:
        with own_run_folder(config.get_base_dir(), overwrite=args.overwrite):
            # every option that differs from this code's defaults: the command reproduces the run whatever the
            # recipe files say later
            write_command_file(config, method_trainer_config(args.method), args.method, args.data,
                               typed=typed_command(args, extra))
            print(f"casa train: config written to {train(config)}", flush=True)
    except RunFolderTaken as err:
        raise CasaError(str(err)) from None
    return 0
