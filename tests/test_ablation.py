"""The ablation tables: row definitions match the paper's tables, and `casa ablate --table all`
runs every row on `tiny` and writes well-formed tables (resumable)."""

from __future__ import annotations

import contextlib
import csv
import json
import shlex
import shutil
import sys
import traceback
from pathlib import Path

import pytest

from casa_plugin.experiments import ablation, ablation_report
from casa_plugin.experiments.ablation_tables import TABLES, load_table
from casa_plugin.experiments.stages import budget_flags


def flags(table, row):
    return next(r for r in load_table(table)["rows"] if r["name"] == row)["flags"]


#: the paper's numbers that this suite compares with (Tables "components", "schedules", "sources" and
#: "signal" of the CASA-SDF paper, ScanNet); the TOML rows carry the same numbers as ``paper``
PAPER_NUMBERS = {
    ("components", "Baseline (static threshold)"): {"acc": 0.035, "comp": 0.048, "fscore": 0.733},
    ("components", "+SAUA"): {"acc": 0.036, "comp": 0.040, "fscore": 0.785},
    ("components", "+CALADT"): {"acc": 0.038, "comp": 0.044, "fscore": 0.755},
    ("components", "Full"): {"acc": 0.033, "comp": 0.035, "fscore": 0.818},
    ("schedules", "Uniform"): {"acc": 0.045, "fscore": 0.710},
    ("schedules", "Static Threshold"): {"acc": 0.039, "fscore": 0.750},
    ("schedules", "Inv-Uncertainty"): {"acc": 0.037, "fscore": 0.768},
    ("schedules", "Annealing"): {"acc": 0.036, "fscore": 0.785},
    ("sources", "Semantic only"): {"acc": 0.038, "fscore": 0.765},
    ("sources", "Photometric only"): {"acc": 0.039, "fscore": 0.758},
    ("sources", "Both"): {"acc": 0.036, "fscore": 0.785},
    ("signal", "Fixed"): {"acc": 0.035, "comp": 0.048, "prec": 0.799, "recall": 0.681, "fscore": 0.733},
    ("signal", "AngMF uncertainty"): {"acc": 0.037, "comp": 0.045, "prec": 0.793, "recall": 0.718, "fscore": 0.753},
    ("signal", "Curvature"): {"acc": 0.038, "comp": 0.044, "prec": 0.790, "recall": 0.732, "fscore": 0.755},
}
#: rows whose numbers differ from those of the row whose setting the paper's text gives them: the schedules
#: table's Static Threshold (F 0.750) is described as the components table's Baseline (0.733, "static binary
#: prior filtering and a globally shared sharpness"); kept as that experiment, named in the TOML
KNOWN_INCONSISTENCIES = {("schedules", "Static Threshold"): ("components", "Baseline (static threshold)")}


def effective_setting(row) -> tuple:
    """What a row trains, by the meaning of its flags: the prior schedule and its knobs, and CALADT's signal
    (None where the sharpness is the global one: casa-monosdf, lambda_H = 0, or the 'fixed' signal, xi = 0)."""
    f = row["flags"]
    if row["method"] == "casa-monosdf":
        schedule, lambda_h, signal = "uniform", 0.0, None
    else:
        schedule = f.get("pipeline.model.saua.schedule", "annealing")
        lambda_h = f.get("pipeline.model.caladt.lambda-h", 1.0)
        signal = f.get("pipeline.model.caladt.signal", "curvature")
    caladt = None if lambda_h == 0.0 or signal == "fixed" else (signal, lambda_h)
    saua = (schedule,) if schedule in ("uniform", "static-threshold", "inverse-uncertainty") else (
        schedule, f.get("pipeline.model.saua.lambda-base", 0.1), f.get("pipeline.model.saua.matched-to"),
        f.get("pipeline.model.saua.reduction", "mean"))
    sources = f.get("pipeline.model.saua.sources", "both") if schedule != "uniform" else None
    losses = tuple(f.get(k) for k in ("pipeline.model.normal-loss", "pipeline.model.mono-normal-loss-mult",
                                      "pipeline.model.depth-loss", "pipeline.model.mono-depth-loss-mult"))
    return saua, sources, caladt, losses


def test_the_tables_carry_the_papers_numbers():
    found = {(t, r["name"]): r["paper"] for t in TABLES for r in load_table(t)["rows"] if "paper" in r}
    assert found == PAPER_NUMBERS


def test_rows_the_paper_reports_alike_are_one_experiment():
    """Derived from the paper's numbers: rows of different tables with the same numbers (on the columns both
    report) are the same experiment; rows with different numbers are different ones, except where the paper's
    text describes one setting for both (KNOWN_INCONSISTENCIES)."""
    rows = {(t, r["name"]): r for t in TABLES for r in load_table(t)["rows"]}
    keys = sorted(PAPER_NUMBERS)
    same_pairs = 0
    for i, a in enumerate(keys):
        for b in keys[i + 1:]:
            common = set(PAPER_NUMBERS[a]) & set(PAPER_NUMBERS[b])
            alike = all(PAPER_NUMBERS[a][c] == PAPER_NUMBERS[b][c] for c in common)
            same = effective_setting(rows[a]) == effective_setting(rows[b])
            if a in KNOWN_INCONSISTENCIES or b in KNOWN_INCONSISTENCIES:
                continue
            assert alike == same, (a, b, effective_setting(rows[a]), effective_setting(rows[b]))
            same_pairs += alike
    # the paper's cross-table identities: Fixed = Baseline, Curvature = +CALADT, Annealing = Both = +SAUA
    assert same_pairs == 5
    for row, described_as in KNOWN_INCONSISTENCIES.items():
        assert PAPER_NUMBERS[row]["fscore"] != PAPER_NUMBERS[described_as]["fscore"]
        assert effective_setting(rows[row]) == effective_setting(rows[described_as])


def test_every_table_has_the_monosdf_reference_row():
    """MonoSDF as users run it: casa-monosdf itself (uniform prior weights, global sharpness), no flags."""
    for table in TABLES:
        row = next(r for r in load_table(table)["rows"] if r["name"] == "MonoSDF (uniform)")
        assert row["method"] == "casa-monosdf" and row["flags"] == {}, table
    # and the paper's Uniform schedule is that setting
    uniform = next(r for r in load_table("schedules")["rows"] if r["name"] == "Uniform")
    reference = next(r for r in load_table("schedules")["rows"] if r["name"] == "MonoSDF (uniform)")
    assert effective_setting(uniform) == effective_setting(reference)


def test_the_rows_on_top_of_monosdf_and_the_literal_reading():
    rows = {r["name"]: r for r in load_table("components")["rows"]}
    # CALADT on uniform priors: the paper's +CALADT with MonoSDF's weights instead of the static threshold
    assert effective_setting(rows["+CALADT (uniform priors)"])[:3] == (("uniform",), None, ("curvature", 1.0))
    for name in ("+SAUA (matched to MonoSDF, ours)", "Full (matched to MonoSDF, ours)"):
        f = rows[name]["flags"]
        assert (f["pipeline.model.saua.lambda-base"], f["pipeline.model.saua.matched-to"]) == ("matched", "uniform")
    # the literal reading: the paper's loss forms and weights, its lambda_base and its sum over rays
    literal = {"pipeline.model.saua.reduction": "sum", "pipeline.model.normal-loss": "cosine",
               "pipeline.model.mono-normal-loss-mult": 0.003, "pipeline.model.depth-loss": "median-l1",
               "pipeline.model.mono-depth-loss-mult": 0.005}
    for name in ("+SAUA (paper-literal)", "Full (paper-literal)"):
        f = rows[name]["flags"]
        assert {k: f[k] for k in literal} == literal and f["pipeline.model.saua.lambda-base"] == 0.1, name
    # their reference is casa-monosdf with the same loss forms and weights
    reference = rows["MonoSDF (uniform, paper losses)"]
    assert reference["method"] == "casa-monosdf"
    assert reference["flags"] == {k: v for k, v in literal.items() if k != "pipeline.model.saua.reduction"}
    # the global-sharpness control: +CALADT with xi = c everywhere, c taken from the +CALADT run
    control = rows["+global sharpness (ours)"]
    assert control["xi_constant_from"] == "+CALADT"
    assert control["flags"] == {**rows["+CALADT"]["flags"], "pipeline.model.caladt.signal": "constant"}
    # the tables run the paper's exact per-sample xi, not the training default (the lattice)
    for table in ("components", "signal"):
        for row in load_table(table)["rows"]:
            if row["flags"].get("pipeline.model.caladt.lambda-h", 0.0) != 0.0:
                assert row["flags"]["pipeline.model.caladt.xi-points"] == "per-sample", (table, row["name"])


def test_row_selection_keeps_the_given_order():
    from casa_plugin.experiments.ablation_tables import selected_rows as _selected_rows

    table = load_table("components")
    assert [r["name"] for r in _selected_rows(table, ["+CALADT", "Baseline (static threshold)"])] == ["+CALADT", "Baseline (static threshold)"]
    assert len(_selected_rows(table, None)) == len(table["rows"])
    with pytest.raises(KeyError, match="no row 'Nope'"):
        _selected_rows(table, ["Nope"])


def test_set_flags_and_list(capsys):
    from casa_plugin.experiments.ablation_tables import parse_set_flags
    from casa_plugin.cli import main as casa_main

    assert parse_set_flags(["pipeline.model.saua.lambda-base=1.0", "--max-num-iterations=500"]) == [
        "--pipeline.model.saua.lambda-base", "1.0", "--max-num-iterations", "500"]
    with pytest.raises(ValueError, match="KEY=VALUE"):
        parse_set_flags(["pipeline.model.saua.lambda-base"])
    assert casa_main(["ablate", "--list", "--table", "components", "--set", "pipeline.model.saua.eta=2.0", "--",
                      "--max-num-iterations", "7"]) == 0
    out = capsys.readouterr().out
    assert "+SAUA (matched, ours)" in out and "--pipeline.model.saua.lambda-base matched" in out
    assert "xi-constant <mean near-surface xi of the '+CALADT' run" in out
    assert out.count("--pipeline.model.saua.eta 2.0 --max-num-iterations 7") == len(load_table("components")["rows"])
    assert "[paper: acc 0.033, comp 0.035, fscore 0.818]" in out  # the paper's Full row beside its flags


def test_saua_tables_are_saua_only():
    # beside the MonoSDF reference row (casa-monosdf: no SAUA, no CALADT)
    schedules = {r["name"]: r["flags"] for r in load_table("schedules")["rows"] if r.get("declared_method", r["method"]) == "casa-sdf"}
    assert [f["pipeline.model.saua.schedule"] for f in schedules.values()] == [
        "uniform", "static-threshold", "inverse-uncertainty", "annealing", "annealing"]
    assert schedules["Annealing (matched, ours)"]["pipeline.model.saua.lambda-base"] == "matched"
    sources = {r["name"]: r["flags"] for r in load_table("sources")["rows"] if r["method"] == "casa-sdf"}
    assert [f["pipeline.model.saua.sources"] for f in sources.values()] == ["sem", "photo", "both"]
    for f in list(schedules.values()) + list(sources.values()):
        assert f["pipeline.model.caladt.lambda-h"] == 0.0  # "under the SAUA-only setting"
    assert all(f["pipeline.model.saua.schedule"] == "annealing" for f in sources.values())


def test_signal_rows():
    """The three signals on each prior setting: uniform (MonoSDF's) and the paper's static threshold."""
    signal = {r["name"]: r["flags"] for r in load_table("signal")["rows"]
              if r.get("declared_method", r["method"]) == "casa-sdf"}
    assert [(f["pipeline.model.saua.schedule"], f["pipeline.model.caladt.signal"]) for f in signal.values()] == [
        ("uniform", "fixed"), ("uniform", "angmf"), ("uniform", "curvature"),
        ("static-threshold", "fixed"), ("static-threshold", "angmf"), ("static-threshold", "curvature")]
    assert all(f["pipeline.model.caladt.lambda-h"] == 1.0 for f in signal.values())
    assert load_table("signal")["columns"] == ["acc", "comp", "prec", "recall", "fscore"]


def test_every_row_parses_as_a_config():
    from casa_plugin.cli.train import build_config, trainer_argv

    for name in TABLES:
        for row in load_table(name)["rows"]:
            method, argv = row.get("declared_method", row["method"]), row.get("declared_argv", row["argv"])
            config = build_config(method, trainer_argv(method, "cpu", None, "outputs", None, "t", argv))
            model = config.pipeline.model
            for key, value in row["flags"].items():
                obj = config
                for part in key.split(".")[:-1]:
                    obj = getattr(obj, part.replace("-", "_"))
                assert getattr(obj, key.split(".")[-1].replace("-", "_")) == value, (name, row["name"], key)
            if row["method"] == "casa-sdf":
                assert model.saua.schedule in ("uniform", "static-threshold", "inverse-uncertainty", "annealing",
                                               "early-release", "mass-preserving", "early-strength")


def run_in_this_process(cmd, log, env=None):
    """The runner's launcher without a new interpreter: the same ``casa`` command line, run by
    ``casa_plugin.cli.main`` here, its output appended to the row's log; its exit code, and 1 for an
    exception (a process that crashed). `test_curve_evaluates_intermediate_checkpoints` launches real ones."""
    from casa_plugin.cli import main as casa_main

    assert cmd[:3] == [sys.executable, "-m", "casa_plugin.cli"], cmd
    with log.open("a") as handle, contextlib.redirect_stdout(handle), contextlib.redirect_stderr(handle):
        handle.write(f"\n$ {shlex.join(cmd)}\n")
        try:
            return casa_main(cmd[3:])
        except SystemExit as stop:
            return stop.code if isinstance(stop.code, int) else 1
        except Exception:  # noqa: BLE001 - what a crashed subprocess would leave in its log
            traceback.print_exc()
            return 1


@pytest.mark.slow
def test_ablate_all_on_tiny(tiny_dataset, tmp_path, monkeypatch):
    """Every row of the four tables: its command lines trained, meshed and evaluated (in this process:
    one interpreter start instead of three per row), the tables written, and a rerun skips finished rows."""
    from casa_plugin.cli import main as casa_main

    monkeypatch.setattr(ablation, "_run", run_in_this_process)
    data = tmp_path / "scene"
    shutil.copytree(tiny_dataset, data)
    out = tmp_path / "ablation"
    argv = ["ablate", "--table", "all", "--data", str(data), "--max-num-iterations", "2", "--resolution", "16",
            "--output", str(out)]
    assert casa_main(argv) == 0
    for name in TABLES:
        table = load_table(name)
        md = (out / f"{name}.md").read_text()
        lines = [l for l in md.splitlines() if l.startswith("| ")]
        assert len(lines) == 1 + len(table["rows"])  # header + one line per row
        with (out / f"{name}.csv").open() as handle:
            records = list(csv.DictReader(handle))
        assert [r["row"] for r in records] == [r["name"] for r in table["rows"]]
        for record in records:
            if record["state"] == "finished":
                assert 0.0 <= float(record["fscore"]) <= 1.0
        assert "casa train" in md or "casa_plugin.cli train" in md
    # every row of every table ran and is a result (finished, or a field without a surface): none failed
    statuses = list((out / "runs").glob("*/*/seed0/status.json"))
    assert len(statuses) == sum(len(load_table(n)["rows"]) for n in TABLES)
    states = {p.parent.parent.name: json.loads(p.read_text())["state"] for p in statuses}
    assert all(state in ablation.RESULT_STATES for state in states.values()), states
    # resumable: a second call skips finished rows (no new log lines for them)
    finished = [p for p in statuses if '"finished"' in p.read_text()]
    assert finished, "no row finished"
    before = {p: (p.parent / "log.txt").stat().st_mtime for p in finished}
    assert casa_main(argv) == 0
    assert all((p.parent / "log.txt").stat().st_mtime == before[p] for p in finished)


@pytest.mark.slow
def test_curve_evaluates_intermediate_checkpoints(tiny_with_caches, tmp_path):
    """--curve-every N meshes and evaluates every N-th step's checkpoint: F-score against iterations."""
    from casa_plugin.cli import main as casa_main

    data = tmp_path / "scene"
    shutil.copytree(tiny_with_caches, data)
    out = tmp_path / "ablation"
    argv = ["ablate", "--table", "components", "--row", "Baseline (static threshold)", "--data", str(data), "--max-num-iterations", "4",
            "--resolution", "24", "--output", str(out), "--curve-every", "2"]
    assert casa_main(argv) == 0
    status = json.loads((out / "runs" / "components" / "baseline-static-threshold" / "seed0" / "status.json").read_text())
    assert status["state"] == "finished", status
    assert [p["step"] for p in status["curve"]] == [2, 3]  # step 2's checkpoint, then the run's final one
    assert status["curve"][-1]["fscore"] == status["metrics"]["fscore"]
    with (out / "components_curve.csv").open() as handle:
        records = list(csv.DictReader(handle))
    assert [(r["row"], int(r["step"])) for r in records] == [("Baseline (static threshold)", 2), ("Baseline (static threshold)", 3)]
    assert all(0.0 <= float(r["fscore"]) <= 1.0 for r in records)
    assert (out / "components_curve.png").stat().st_size > 0
    assert not list((out / "runs").rglob("curve/mesh-*.ply"))  # intermediate meshes are not kept


def test_the_curve_figure_has_a_panel_per_measured_column(tmp_path):
    """F, high-frequency F and thin-part recall each get a panel; a column no run measured gets none; the
    csv keeps every point, the mean over seeds is what a panel plots."""
    from PIL import Image

    table = {"table": "thin", "rows": [{"name": "A"}, {"name": "B"}]}

    def point(step, f, thin):
        return {"step": step, "fscore": f, "fscore_planar": f, "fscore_high_frequency": f / 2, "thin_recall": thin}

    statuses = {"A": [{"state": "finished", "seed": 0, "curve": [point(9, 0.5, 0.2), point(19, 0.7, 0.3)]},
                      {"state": "failed", "seed": 1, "curve": [point(9, 0.9, 0.9)]}],
                "B": [{"state": "finished", "seed": 0, "curve": [point(19, 0.6, 0.4)]}]}
    path = ablation_report.write_curve(table, statuses, tmp_path)
    with path.open() as handle:
        records = list(csv.DictReader(handle))
    assert [(r["row"], r["seed"], r["step"]) for r in records] == [("A", "0", "9"), ("A", "0", "19"), ("B", "0", "19")]
    wide = Image.open(path.with_suffix(".png")).size[0]
    for runs in statuses.values():
        for run in runs:
            for p in run["curve"]:
                p["thin_recall"] = None
    narrow = Image.open(ablation_report.write_curve(table, statuses, tmp_path).with_suffix(".png")).size[0]
    assert abs(wide / narrow - 1.5) < 0.02  # three panels, then two
    assert ablation_report.write_curve(table, {"A": [], "B": []}, tmp_path / "none") is None


def test_curve_every_must_be_positive(tiny_dataset, tmp_path, capsys):
    from casa_plugin.cli import main as casa_main

    code = casa_main(["ablate", "--table", "components", "--row", "Baseline (static threshold)", "--data", str(tiny_dataset),
                      "--output", str(tmp_path / "out"), "--curve-every", "0"])
    assert code != 0
    assert "--curve-every must be a positive" in capsys.readouterr().err
    assert not (tmp_path / "out").exists()  # refused before anything is written


class FakeCasa:
    """Stands in for the runner's subprocesses: records each ``casa`` command and leaves what the real
    one leaves (a run folder with a checkpoint, a mesh, a metrics file). ``codes[sub]``: exit codes to
    return; ``raise_on_train``: the process is killed during training (after its first checkpoint)."""

    def __init__(self):
        self.commands, self.codes, self.raise_on_train = [], {}, False

    def __call__(self, cmd, log, env=None):
        args = cmd[3:]
        self.commands.append(args)
        with log.open("a") as handle:
            handle.write("$ casa " + " ".join(args) + "\n")
        sub = args[0]
        value = {args[i]: args[i + 1] for i in range(len(args) - 1) if args[i].startswith("--")}
        if sub == "train" and "--resume" not in value:
            run_dir = Path(value["--output-dir"]) / "run" / value["--method"] / "run"
            (run_dir / "nerfstudio_models").mkdir(parents=True)
            (run_dir / "config.yml").write_text("fake\n")
            (run_dir / "nerfstudio_models" / "step-000000001.ckpt").write_bytes(b"ckpt")
            if self.raise_on_train:
                raise KeyboardInterrupt
        if sub == "extract-mesh" and self.codes.get(sub, 0) == 0:
            Path(value["--output"]).write_text("mesh\n")
        if sub == "eval" and self.codes.get(sub, 0) == 0:
            Path(value["--output"]).write_text(json.dumps({
                "metrics": {"acc": 0.03, "comp": 0.05, "prec": 0.9, "recall": 0.8, "fscore": 0.85},
                "regions": {"planar": {"fscore": 0.9}, "high_frequency": {"fscore": 0.6}}}))
        return self.codes.get(sub if "--resume" not in value else "resume", 0)

    def subcommands(self):
        return [c[0] + (" --resume" if "--resume" in c else "") for c in self.commands]


def _row(table, name):
    return next(r for r in load_table(table)["rows"] if r["name"] == name)


def _run_row(tmp_path, table, name, seed=0, row=None):
    data = tmp_path / "scene"
    data.mkdir(exist_ok=True)
    from casa_plugin.experiments.study import StudySettings

    study = StudySettings(data=data, out=tmp_path / "out", recipe="cpu", iterations=4, resolution=24)
    return ablation.run_row(table, row or _row(table, name), seed, study)


@pytest.fixture()
def fake_casa(monkeypatch):
    fake = FakeCasa()
    monkeypatch.setattr(ablation, "_run", fake)
    return fake


def test_rows_that_are_one_experiment_share_one_run(tmp_path, fake_casa):
    first = _run_row(tmp_path, "components", "Baseline (static threshold)")
    assert first["state"] == "finished" and fake_casa.subcommands() == ["train", "extract-mesh", "eval"]
    # the schedules table's Static Threshold has the Baseline's flags: its result, nothing run
    shared = _run_row(tmp_path, "schedules", "Static Threshold")
    assert fake_casa.subcommands() == ["train", "extract-mesh", "eval"]
    assert shared["same_run_as"] == "runs/components/baseline-static-threshold/seed0"
    assert shared["metrics"] == first["metrics"] and shared["row"] == "Static Threshold"
    assert json.loads((tmp_path / "out/runs/schedules/static-threshold/seed0/status.json").read_text()) == shared
    # the order of the flags does not matter ...
    reordered = dict(_row("components", "Baseline (static threshold)"), name="Reordered")
    reordered["argv"] = reordered["argv"][2:] + reordered["argv"][:2]
    assert _run_row(tmp_path, "components", "Reordered", row=reordered)["same_run_as"] == shared["same_run_as"]
    # ... but another seed, another flag value or another mesh resolution is another experiment
    assert "same_run_as" not in _run_row(tmp_path, "schedules", "Static Threshold", seed=1)
    assert "same_run_as" not in _run_row(tmp_path, "schedules", "Inv-Uncertainty")
    assert fake_casa.subcommands().count("train") == 3
    base = ablation._read_json(tmp_path / "out/runs/components/baseline-static-threshold/seed0/status.json")
    assert ablation.run_identity(base) != ablation.run_identity(
        dict(base, commands=[base["commands"][0], base["commands"][1].replace("--resolution 24", "--resolution 32")]))


def test_a_field_without_surface_is_a_result_not_a_failure(tmp_path, fake_casa):
    from casa_plugin.exit_codes import NO_SURFACE as NO_SURFACE_EXIT_CODE

    fake_casa.codes["extract-mesh"] = NO_SURFACE_EXIT_CODE
    status = _run_row(tmp_path, "components", "+SAUA")
    assert status["state"] == "no-surface" and fake_casa.subcommands() == ["train", "extract-mesh"]  # no eval
    assert status["metrics"]["fscore"] == 0.0 and status["metrics"]["acc"] is None
    assert _run_row(tmp_path, "components", "+SAUA") == status  # a result: a rerun keeps it
    assert fake_casa.subcommands() == ["train", "extract-mesh"]
    other = dict(status, seed=1, state="finished", metrics=dict(status["metrics"], acc=0.04, fscore=0.5),
                 regions={"planar": 0.9, "transitional": None, "high_frequency": 0.6}, parts=None)
    table = load_table("components")
    statuses = {row["name"]: [] for row in table["rows"]}
    statuses["+SAUA"] = [status, other]
    md = ablation_report.write_table(table, statuses, tmp_path, "header").read_text()
    line = next(l for l in md.splitlines() if l.startswith("| +SAUA |"))
    assert "| 0.040 |" in line  # accuracy: the seed with a surface only
    assert "0.250 ± 0.354" in line  # F: the seed without a surface counts as 0
    assert "2/2 (seed 0: no surface, F = 0) |" in line
    # ... in the regions the GT has (planar, high-frequency: the evaluated run scored them); not elsewhere
    cells = [c.strip() for c in line.strip("|").split("|")]
    assert cells[4:9] == ["0.450 ± 0.636", "n/a", "0.300 ± 0.424", "n/a", "n/a"]  # no part labels in this GT
    with (tmp_path / "components.csv").open() as handle:
        record = next(r for r in csv.DictReader(handle) if r["row"] == "+SAUA" and r["seed"] == "0")
    assert (record["state"], record["fscore"], record["fscore_planar"]) == ("no-surface", "0.0", "0.0")
    assert record["fscore_transitional"] == record["thin_recall"] == record["acc"] == ""  # the same, per run
    # any other extraction failure is a failure, retried on a rerun
    fake_casa.codes["extract-mesh"] = 1
    assert _run_row(tmp_path, "components", "+SAUA", seed=1)["state"] == "failed"


def test_a_killed_training_is_resumed_not_restarted(tmp_path, fake_casa):
    fake_casa.raise_on_train = True
    with pytest.raises(KeyboardInterrupt):
        _run_row(tmp_path, "components", "Baseline (static threshold)")
    status_path = tmp_path / "out/runs/components/baseline-static-threshold/seed0/status.json"
    assert json.loads(status_path.read_text())["state"] == "running"  # the table says "not finished"
    fake_casa.raise_on_train = False
    status = _run_row(tmp_path, "components", "Baseline (static threshold)")
    assert status["state"] == "finished" and status["resumed"] is True
    assert fake_casa.subcommands() == ["train", "train --resume", "extract-mesh", "eval"]
    run_dir = tmp_path / "out/runs/components/baseline-static-threshold/seed0/run/casa-sdf/run"
    assert fake_casa.commands[1] == ["train", "--resume", str(run_dir)]


def test_a_finished_training_whose_eval_failed_is_not_trained_again(tmp_path, fake_casa):
    fake_casa.codes["eval"] = 1
    assert _run_row(tmp_path, "components", "Baseline (static threshold)")["failed_stage"] == "eval"
    fake_casa.codes["eval"] = 0
    assert _run_row(tmp_path, "components", "Baseline (static threshold)")["state"] == "finished"
    # `casa train --resume` of a finished run trains no step; then the mesh and the evaluation again
    assert fake_casa.subcommands() == ["train", "extract-mesh", "eval", "train --resume", "extract-mesh", "eval"]


def test_what_cannot_be_resumed_is_trained_from_the_start_in_a_clean_folder(tmp_path, fake_casa):
    fake_casa.codes["eval"] = 1
    _run_row(tmp_path, "components", "Baseline (static threshold)")
    run_dir = tmp_path / "out/runs/components/baseline-static-threshold/seed0/run/casa-sdf/run"
    (run_dir / "nerfstudio_models" / "step-000000099.ckpt").write_bytes(b"stale")
    fake_casa.codes.update(eval=0, resume=2)  # e.g. no readable checkpoint
    assert _run_row(tmp_path, "components", "Baseline (static threshold)")["state"] == "finished"
    assert fake_casa.subcommands()[3:] == ["train --resume", "train", "extract-mesh", "eval"]
    assert not (run_dir / "nerfstudio_models" / "step-000000099.ckpt").exists()  # never mixed into the new run
    # changed flags: the finished run is not resumed; a new one runs, and the earlier result is kept aside
    (run_dir / "nerfstudio_models" / "step-000000099.ckpt").write_bytes(b"stale")
    changed = dict(_row("components", "Baseline (static threshold)"))
    changed["argv"] = changed["argv"] + ["--pipeline.model.saua.eta", "2.0"]
    assert _run_row(tmp_path, "components", "Baseline (static threshold)", row=changed)["state"] == "finished"
    assert fake_casa.subcommands()[7:] == ["train", "extract-mesh", "eval"]
    assert not (run_dir / "nerfstudio_models" / "step-000000099.ckpt").exists()
    kept = tmp_path / "out/runs/components/baseline-static-threshold/seed0.replaced-1"
    assert json.loads((kept / "status.json").read_text())["flags"] == [*_row("components", "Baseline (static threshold)")["argv"],
                                                                        "--machine.seed", "0",
                                                                        *budget_flags(4),
                                                                        "--steps-per-save", "4",
                                                                        # the cpu recipe's settings that follow
                                                                        # the budget, at 4 steps
                                                                        "--optimizers.fields.scheduler.warm-up-end",
                                                                        "0", "--pipeline.model.cos-anneal-end", "2",
                                                                        "--steps-per-eval-image", "2",
                                                                        "--steps-per-eval-batch", "2"]
    assert (kept / "run/casa-sdf/run/nerfstudio_models/step-000000099.ckpt").is_file()


def test_the_same_flags_in_another_order_or_given_twice_keep_the_result(tmp_path, fake_casa):
    first = _run_row(tmp_path, "components", "+CALADT")
    row = dict(_row("components", "+CALADT"))
    # e.g. a --set that repeats a flag the table file now pins, in another place on the line
    row["argv"] = row["argv"][2:] + row["argv"][:2] + ["--pipeline.model.caladt.xi-points", "per-sample"]
    assert _run_row(tmp_path, "components", "+CALADT", row=row) == first
    assert fake_casa.subcommands() == ["train", "extract-mesh", "eval"]  # nothing ran again
    assert not list((tmp_path / "out/runs/components/caladt").glob("seed0.replaced-*"))
    assert not ablation.same_flag_set(["--a", "1"], ["--a", "2"]) and ablation.same_flag_set(["--a", "1"], ["--a", "2",
                                                                                                             "--a", "1"])


def test_a_same_run_as_row_is_its_targets_task():
    """"Fixed (uniform priors)" is the "MonoSDF (uniform)" run and "Fixed" the components table's Baseline: the
    runner gives each pair one identity (so one training), and the other rows keep their own."""
    from pathlib import Path

    from casa_plugin.experiments.identity import task_identity
    from casa_plugin.experiments.study import StudySettings

    rows = {r["name"]: r for name in TABLES for r in load_table(name)["rows"]}

    def identity(name):
        return task_identity(rows[name], 0, StudySettings(data=Path("data/room"), out=Path("out"), recipe="cpu"))

    assert identity("Fixed (uniform priors)") == identity("MonoSDF (uniform)")
    assert identity("Fixed") == identity("Baseline (static threshold)")
    assert identity("Uniform") == identity("MonoSDF (uniform)")
    assert identity("AngMF uncertainty (uniform priors)") != identity("MonoSDF (uniform)")
