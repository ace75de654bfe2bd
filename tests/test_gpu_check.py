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
    assert [s["stage"] for s in report["stages"]] == ["tests", "data", "tiny", "tiny-caches", "paper", "caladt",
                                                       "audit", "precompute", "train-short", "extract"]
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


def test_the_cuda_rows_replace_the_marked_block_of_docs_performance(tmp_path):
    import sys

    sys.path.insert(0, str(ROOT / "bench"))
    try:
        import gpu_check
    finally:
        sys.path.pop(0)
    doc = tmp_path / "performance.md"
    doc.write_text(f"before\n{gpu_check.MARKERS[0]}\nold rows\n{gpu_check.MARKERS[1]}\nafter\n")
    report = {"device": "NVIDIA H100", "torch": "2.x", "stages": [
        {"stage": "paper", "ok": True, "returncode": 0, "seconds": 12.5, "command": "x", "s_per_it": 0.1}]}
    assert gpu_check.write_performance_rows(report, doc)
    text = doc.read_text()
    assert "old rows" not in text and text.startswith("before\n") and text.endswith("after\n")
    assert "| paper | yes | 12.5 | s_per_it 0.100 |" in text and "NVIDIA H100" in text
    assert gpu_check.MARKERS[0] in (ROOT / "docs" / "performance.md").read_text()
    doc.write_text("no markers\n")
    assert not gpu_check.write_performance_rows(report, doc)
