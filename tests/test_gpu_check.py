"""bench/gpu_check.sh --dry-run: every stage's command exists and its arguments parse, without CUDA."""

from __future__ import annotations

import json
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent


def test_gpu_check_dry_run(tmp_path):
    out = subprocess.run(["bash", str(ROOT / "bench" / "gpu_check.sh"), "--dry-run", "--out", str(tmp_path)],
                         cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert out.returncode == 0, out.stdout + out.stderr
    report = json.loads((tmp_path / "gpu_check.json").read_text())
    assert report["dry_run"] is True
    assert [s["stage"] for s in report["stages"]] == ["tests", "data", "paper", "caladt", "precompute",
                                                       "train-short", "extract"]
    assert all(s["ok"] for s in report["stages"]), report
    assert "| paper | yes |" in (tmp_path / "gpu_check.md").read_text()


def test_gpu_check_dry_run_catches_a_bad_argument(tmp_path, monkeypatch):
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import gpu_check
    finally:
        sys.path.pop(0)
    assert gpu_check._check_arguments([sys.executable, "-m", "casa_plugin.cli", "extract-mesh", "--nope"]) != ""
    assert "--no-such-flag" in gpu_check._check_arguments(
        [sys.executable, str(ROOT / "bench" / "iteration_cost.py"), "--no-such-flag"])
    assert gpu_check._check_arguments([sys.executable, str(ROOT / "bench" / "iteration_cost.py"), "--iters", "5"]) == ""
