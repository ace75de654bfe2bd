"""Every ablation run records where and from what code it came (``status.json``'s ``provenance``), the tables
show it, and ``casa ablate --report-only`` warns about a difference taken between runs of two machines."""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys

import pytest

from casa_plugin.experiments import provenance as P
from casa_plugin.experiments.ablation_tables import load_table

METRICS = {"acc": 0.03, "comp": 0.06, "prec": 0.9, "recall": 0.8, "fscore": 0.85}


def _provenance(cpu="AMD EPYC 7763 64-Core Processor", threads=2, commit="0123456789abcdef" * 2 + "01234567",
                dirty=False):
    return {"commit": commit, "dirty": dirty, "cpu": cpu, "threads": threads,
            "versions": {"torch": "2.1.2", "nerfstudio": "1.1.5", "casa-sdf": "0.1.0"}}


def _done(seed=0, **fields):
    return {"state": "finished", "seed": seed, "commands": ["casa train ..."], "metrics": dict(METRICS),
            "regions": {"planar": 0.86, "high_frequency": 0.61}, "parts": {}, **fields}


def _in_git_checkout() -> bool:
    return shutil.which("git") is not None and P._git(["rev-parse", "--is-inside-work-tree"], P.PACKAGE_DIR) == "true"


def test_this_checkout_s_provenance():
    record = P.collect(env={"OMP_NUM_THREADS": "3"})
    assert set(record) == {"commit", "dirty", "cpu", "threads", "versions"}
    assert record["threads"] == 3 and record["cpu"] and isinstance(record["cpu"], str)
    assert P.training_threads({}) == os.cpu_count() and P.training_threads({"OMP_NUM_THREADS": "x"}) == os.cpu_count()
    assert record["versions"]["torch"] and record["versions"]["nerfstudio"] == "1.1.5"
    assert record["versions"]["casa-sdf"]
    if _in_git_checkout():
        assert re.fullmatch(r"[0-9a-f]{40}", record["commit"]) and isinstance(record["dirty"], bool)
    else:
        assert record["commit"] is None and record["dirty"] is None
    json.dumps(record)  # status.json holds it as it is


def test_the_module_imports_no_torch():
    code = "import sys; import casa_plugin.experiments.provenance as p; p.collect(); print('torch' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


@pytest.mark.skipif(shutil.which("git") is None, reason="no git on this machine")
def test_dirty_detection_in_a_temporary_repository(tmp_path):
    repo = tmp_path / "repo"
    repo.mkdir()
    git = ["git", "-c", "user.name=t", "-c", "user.email=t@example.com", "-c", "commit.gpgsign=false"]
    (repo / "tracked.py").write_text("x = 1\n")
    for args in (["init", "-q"], ["add", "tracked.py"], ["commit", "-q", "-m", "one"]):
        subprocess.run(git + args, cwd=repo, check=True, capture_output=True)
    commit = P.git_commit(repo)
    assert re.fullmatch(r"[0-9a-f]{40}", commit)
    assert P.git_dirty(repo) is False
    (repo / "untracked.txt").write_text("not part of the code\n")
    assert P.git_dirty(repo) is False  # untracked files are not the code that ran
    (repo / "tracked.py").write_text("x = 2\n")
    assert P.git_dirty(repo) is True
    record = P.collect(source=repo)
    assert record["commit"] == commit and record["dirty"] is True
    assert P.commit_text(record) == commit[:7] + "+dirty"
    # outside a checkout (or without git): nothing to tell, and no error
    plain = tmp_path / "plain"
    plain.mkdir()
    assert P.git_commit(plain) is None and P.git_dirty(plain) is None
    assert P.commit_text(P.collect(source=plain)) == "unknown commit"


def test_git_missing_is_tolerated(monkeypatch, tmp_path):
    monkeypatch.setenv("PATH", str(tmp_path))  # no git on the PATH
    assert P.git_commit() is None and P.git_dirty() is None


def test_table_shows_commit_and_machine_and_older_runs_as_before_provenance(tmp_path):
    from casa_plugin.experiments.ablation_report import write_table

    table = load_table("components")
    statuses = {row["name"]: [] for row in table["rows"]}
    statuses["MonoSDF (uniform)"] = [_done(0, provenance=_provenance()), _done(1, provenance=_provenance())]
    statuses["+SAUA"] = [_done(0)]  # a run recorded before runs kept a provenance
    statuses["+CALADT"] = [_done(0, provenance=_provenance(dirty=True)),
                           _done(1, provenance=_provenance(cpu="Intel Xeon", threads=1))]
    md = write_table(table, statuses, tmp_path, "header").read_text()
    lines = {l.split(" | ")[0][2:]: l for l in md.splitlines() if l.startswith("| ")}
    header = lines["Row"]
    assert header.endswith("| seeds | commit | machine |")
    assert lines["MonoSDF (uniform)"].endswith(
        "| 2/2 | 0123456 | AMD EPYC 7763 64-Core Processor, 2 threads |")
    assert lines["+SAUA"].endswith("| 1/1 | before provenance | before provenance |")
    assert lines["+CALADT"].endswith("| seed 0: 0123456+dirty; seed 1: 0123456 | seed 0: AMD EPYC 7763 64-Core "
                                     "Processor, 2 threads; seed 1: Intel Xeon, 1 thread |")
    assert lines["Baseline (static threshold)"].endswith("| 0/0 |  |  |")  # not run yet: nothing to show
    assert all(l.count("|") == header.count("|") for l in lines.values())  # every row has every column
    # the csv keeps its columns, the provenance at the end
    csv_lines = (tmp_path / "components.csv").read_text().splitlines()
    assert csv_lines[0].endswith(",seconds_per_step,commit,dirty,cpu,threads")
    assert csv_lines[0].startswith("table,row,seed,state,acc,comp,prec,recall,fscore,")
    saua_line = next(l for l in csv_lines if l.startswith("components,+SAUA,0,"))
    assert saua_line.endswith(",,,,")  # before provenance: empty


def test_a_resumed_run_says_where_it_began():
    later = dict(_provenance(cpu="Intel Xeon"), resumed_from=_provenance())
    assert P.machine_text(later) == "Intel Xeon, 2 threads (began on AMD EPYC 7763 64-Core Processor, 2 threads)"
    assert P.commit_text(later) == "0123456"  # the same code: nothing to add
    assert P.run_provenance(env={"OMP_NUM_THREADS": "1"}, earlier=_provenance(cpu="elsewhere"))["resumed_from"][
        "cpu"] == "elsewhere"
    same = P.collect(env={"OMP_NUM_THREADS": "1"})
    assert "resumed_from" not in P.run_provenance(env={"OMP_NUM_THREADS": "1"}, earlier=same)


def test_differences_between_runs():
    a = _provenance()
    assert P.differences(a, dict(a)) == []
    assert P.differences(a, dict(a, cpu="Intel Xeon")) == ["machine"]
    assert P.differences(a, dict(a, threads=8)) == ["machine"]
    assert P.differences(a, dict(a, commit="f" * 40)) == ["commit"]
    assert P.differences(a, dict(a, dirty=True)) == ["commit"]
    assert P.differences(a, dict(a, versions={})) == []  # the versions follow from the commit's environment
    assert P.differences(a, None) == [] and P.differences(None, None) == []  # before provenance: cannot tell


def test_report_only_warns_about_a_difference_across_two_machines(tiny_dataset, tmp_path, capsys):
    from casa_plugin.cli import main as casa_main

    out = tmp_path / "ablation"
    runs = {("monosdf-uniform", 0): _done(0, provenance=_provenance()),
            ("monosdf-uniform", 1): _done(1, provenance=_provenance()),
            ("caladt-uniform-priors", 0): _done(0, provenance=_provenance()),  # same machine: no warning
            ("caladt-uniform-priors", 1): _done(1, provenance=_provenance(cpu="Intel Xeon", threads=1)),
            ("saua-matched-to-monosdf-ours", 0): _done(0),  # before provenance: cannot tell, no warning
            ("saua-matched-to-monosdf-ours", 1): _done(1, provenance=_provenance(commit="f" * 40))}
    for (slug, seed), status in runs.items():
        folder = out / "runs" / "components" / slug / f"seed{seed}"
        folder.mkdir(parents=True)
        (folder / "status.json").write_text(json.dumps(status))
    argv = ["ablate", "--table", "components", "--data", str(tiny_dataset), "--seeds", "0,1", "--output", str(out),
            "--report-only", "--row", "MonoSDF (uniform)", "--row", "+CALADT (uniform priors)",
            "--row", "+SAUA (matched to MonoSDF, ours)"]
    capsys.readouterr()
    assert casa_main(argv) == 0
    warnings = [l for l in capsys.readouterr().err.splitlines() if "warning" in l]
    assert warnings == [
        "casa ablate: warning: components: Δ of '+CALADT (uniform priors)' to 'MonoSDF (uniform)' at seed 1 compares "
        "runs from different machines (Intel Xeon, 1 thread vs AMD EPYC 7763 64-Core Processor, 2 threads)",
        "casa ablate: warning: components: Δ of '+SAUA (matched to MonoSDF, ours)' to 'MonoSDF (uniform)' at seed 1 "
        "compares runs from different commits (fffffff vs 0123456)"]
    md = (out / "components.md").read_text()
    assert "| before provenance | before provenance |" not in md  # seed 0 without, seed 1 with: per seed
    assert "seed 0: before provenance; seed 1: fffffff" in md


def test_a_row_run_records_its_provenance(tmp_path, monkeypatch):
    """The runner writes the provenance into status.json when the training starts (the children stand in)."""
    from test_ablation import FakeCasa, _run_row

    from casa_plugin.experiments import ablation

    fake = FakeCasa()
    monkeypatch.setattr(ablation, "_run", fake)
    status = _run_row(tmp_path, "components", "+SAUA")
    assert status["state"] == "finished"
    written = json.loads((tmp_path / "out/runs/components/saua/seed0/status.json").read_text())
    assert written["provenance"] == status["provenance"]
    assert set(written["provenance"]) == {"commit", "dirty", "cpu", "threads", "versions"}
    assert written["provenance"]["threads"] == P.training_threads()
