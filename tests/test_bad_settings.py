"""Settings that make no sense are refused where the config is built, in one line naming the flag and its range,
before anything is written: by ``ns-train casa-sdf``, ``casa train``, ``casa ablate`` and ``casa demo`` alike, and
when a run folder's config.yml holds one. A row per setting; then each path."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from bad_input_helpers import FAST_TRAIN, assert_one_clear_line, run_casa, train_argv
from casa_plugin import exit_codes

CALADT, SAUA, MODEL = "--pipeline.model.caladt.", "--pipeline.model.saua.", "--pipeline.model."

#: (flags, words of the one line); each on casa-sdf (every casa setting exists there)
SETTINGS = [
    ([SAUA + "lambda-base", "-1"], ["saua.lambda-base must be a finite number > 0", "got -1"]),
    ([SAUA + "lambda-base", "nan"], ["saua.lambda-base must be a finite number > 0", "nan"]),
    ([SAUA + "eta", "nan"], ["saua.eta must be a finite number > 0"]),
    ([SAUA + "eta", "0"], ["saua.eta must be a finite number > 0", "got 0", "schedule uniform"]),
    ([SAUA + "eps", "-1"], ["saua.eps must be a finite number > 0", "1 - U_total + eps"]),
    ([SAUA + "threshold", "1.5"], ["saua.threshold must be a finite number in (0, 1]", "1.5"]),
    ([SAUA + "release-power", "-2"], ["saua.release-power must be a finite number >= 0"]),
    ([CALADT + "lambda-h", "-50"], ["caladt.lambda-h must be a finite number >= 0", "-50", "negative"]),
    ([CALADT + "lambda-h", "inf"], ["caladt.lambda-h must be a finite number >= 0", "inf"]),
    ([CALADT + "alpha-h", "0"], ["caladt.alpha-h must be a finite number > 0"]),
    ([CALADT + "delta-rel", "0"], ["caladt.delta-rel must be a finite number in (0, 1]", "delta = delta-rel x R"]),
    ([CALADT + "xi-constant", "5"], ["caladt.xi-constant must be a finite number in [0, 1]", "got 5"]),
    ([CALADT + "lattice-resolution", "0"], ["caladt.lattice-resolution must be an integer >= 1", "got 0"]),
    ([CALADT + "tau-0", "0.8", CALADT + "tau-1", "0.3"], ["caladt.tau-0 must be below", "caladt.tau-1", "0.8"]),
    ([CALADT + "tau-1", "1.5"], ["caladt.tau-1 must be a finite number in [0, 1]"]),
    ([CALADT + "band-m", "-0.1"], ["caladt.band-m must be a finite number > 0"]),
    ([CALADT + "xi-quantile", "1"], ["caladt.xi-quantile must be a finite number in (0, 1)"]),
    ([MODEL + "eikonal-loss-mult", "nan"], ["model.eikonal-loss-mult must be a finite number >= 0"]),
    ([MODEL + "mono-depth-loss-mult", "-0.1"], ["model.mono-depth-loss-mult must be a finite number >= 0"]),
    ([MODEL + "num-samples", "0"], ["model.num-samples must be an integer >= 1"]),
    (["--pipeline.datamanager.pixel-sampler.guided-share", "2"], ["guided-share must be a finite number in [0, 1]"]),
]


@pytest.mark.parametrize("flags, words", SETTINGS, ids=[" ".join(f[0].split(".")[-2:]) + "=" + f[1]
                                                        for f, _ in SETTINGS])
def test_a_bad_setting_is_refused_in_one_line_before_anything_is_written(flags, words, tiny_dataset, tmp_path,
                                                                         capsys):
    code, out, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", *flags, method="casa-sdf"), capsys)
    assert_one_clear_line(code, err, exit_codes.REFUSED, words)
    assert "max_num_iterations" not in out  # no config dump: refused while the config was built
    assert not (tmp_path / "out").exists()


def test_the_documented_switches_are_accepted_and_named():
    """lambda-h 0 and schedule uniform turn the mechanisms off; they build, and the training's log names them."""
    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.casa_sdf import mechanisms_off

    argv = trainer_argv("casa-sdf", "cpu", None, Path("outputs"), None, "run",
                        [CALADT + "lambda-h", "0", SAUA + "schedule", "uniform", SAUA + "eta", "0"])
    config = build_config("casa-sdf", argv)
    assert mechanisms_off(config.pipeline.model) == [
        "CALADT is off (--pipeline.model.caladt.lambda-h 0): one global NeuS sharpness",
        "SAUA is off (--pipeline.model.saua.schedule uniform): every prior weight is 1"]
    assert mechanisms_off(build_config("casa-sdf", trainer_argv("casa-sdf", "cpu", None, Path("outputs"), None,
                                                                "run", [])).pipeline.model) == []


def test_ns_train_refuses_a_bad_setting_in_one_line_and_writes_nothing(tiny_dataset, tmp_path):
    ns_train = Path(sys.executable).with_name("ns-train")
    out = tmp_path / "out"
    done = subprocess.run([str(ns_train), "casa-sdf", "--data", str(tiny_dataset), "--output-dir", str(out),
                           CALADT + "lattice-resolution", "0"], capture_output=True, text=True, timeout=300,
                          env=dict(os.environ, OMP_NUM_THREADS="1"))
    assert done.returncode == exit_codes.REFUSED, done.stderr[-3000:]
    assert "Traceback" not in done.stderr and "╭" not in done.stderr, done.stderr[-3000:]
    lines = [line for line in done.stderr.splitlines() if ": error: " in line]
    assert len(lines) == 1 and lines[0].startswith("ns-train: error: --pipeline.model.caladt.lattice-resolution "
                                                   "must be an integer >= 1"), done.stderr[-3000:]
    assert "max_num_iterations" not in done.stdout  # refused before nerfstudio printed (and saved) its config
    assert not out.exists()


def test_casa_ablate_refuses_a_bad_setting_for_every_row_before_any_row_runs(tiny_dataset, tmp_path, capsys):
    out = tmp_path / "abl"
    code, _, err = run_casa(["ablate", "--table", "components", "--data", tiny_dataset, "--output", out, "--",
                             *FAST_TRAIN, MODEL + "eikonal-loss-mult", "-1"], capsys)
    assert_one_clear_line(code, err, exit_codes.REFUSED, ["model.eikonal-loss-mult must be a finite number >= 0",
                                                          "in the flags given to every row"])
    assert not out.exists()


def test_casa_demo_refuses_a_bad_setting_before_it_synthesises_anything(tmp_path, capsys, monkeypatch):
    from casa_plugin.cli import demo

    original = demo._demo_row

    def bad_row(name):
        row = original(name)
        return dict(row, flags={**row["flags"], "pipeline.model.saua.lambda-base": -1.0})

    monkeypatch.setattr(demo, "_demo_row", bad_row)
    out = tmp_path / "demo"
    code, _, err = run_casa(["demo", "--output", out, "--preset", "tiny"], capsys)
    assert_one_clear_line(code, err, exit_codes.REFUSED, ["saua.lambda-base must be a finite number > 0"])
    assert not out.exists()


def test_a_run_folder_whose_config_holds_a_bad_setting_is_refused(tmp_path):
    """A config.yml is read without __post_init__: the reader walks it and refuses a bad value the same way."""
    import yaml

    from casa_plugin.experiments.stages import build_config, trainer_argv
    from casa_plugin.ns.checkpoint import CheckpointError
    from casa_plugin.ns.run_reader import read_config

    config = build_config("casa-sdf", trainer_argv("casa-sdf", "cpu", None, tmp_path, "exp", "run", []))
    path = tmp_path / "config.yml"
    path.write_text(yaml.dump(config))
    assert read_config(path).pipeline.model.caladt.lambda_h == config.pipeline.model.caladt.lambda_h
    config.pipeline.model.caladt.lambda_h = -50.0  # as an edited file would hold it
    path.write_text(yaml.dump(config))
    with pytest.raises(CheckpointError, match=r"config\.yml: --pipeline\.model\.caladt\.lambda-h must be a finite "
                                              r"number >= 0 \(got -50\.0\)"):
        read_config(path)


def test_help_casa_lists_every_casa_flag_and_each_is_a_real_flag(capsys):
    """`casa train --help-casa`: each CALADT / SAUA / guided-ray flag with its default, and every line's flag and
    default parse as ns-train casa-sdf options giving that default back."""
    import re

    from casa_plugin.experiments.stages import build_config, trainer_argv

    code, out, _ = run_casa(["train", "--help-casa"], capsys)
    assert code == 0
    rows = re.findall(r"^  (--\S+) (\S+) \(default: (.*)\)$", out, flags=re.M)
    names = [flag for flag, _, _ in rows]
    for expected in (CALADT + "lambda-h", CALADT + "tau-0", CALADT + "xi-points", SAUA + "lambda-base",
                     SAUA + "matched-to", SAUA + "eta", "--pipeline.datamanager.pixel-sampler.guide"):
        assert expected in names, expected
    argv = []
    for flag, _, default in rows:
        if default != "None":
            argv += [flag, default.strip("'")]
    config = build_config("casa-sdf", trainer_argv("casa-sdf", "cpu", None, Path("outputs"), None, "run", argv))
    model = config.pipeline.model
    assert (model.caladt.lambda_h, model.saua.lambda_base, model.saua.matched_to) == (1.0, "matched", "uniform")
    assert len(out.splitlines()) < 150  # a page, not ns-train's several hundred lines
