"""The GPU check: one short script for the day a CUDA machine is lent (<= 8 minutes on one H100).

    .venv/bin/python bench/gpu_check.py --out docs/results/gpu_check        # on a CUDA machine
    .venv/bin/python bench/gpu_check.py --dry-run --out /tmp/gpu_check     # anywhere: checks what it calls

Stages (each a subprocess with its own time limit; a failed stage is recorded, the others still run):
  tests       the CUDA-capable tests (CASA_TEST_DEVICE=cuda: casa-sdf vs casa-monosdf exactness, SAUA, CALADT)
  paper       the paper recipe (1024 rays, 8x256 MLP, 64+64 samples) for 2,000 steps: s/it and peak CUDA
              memory, beside the paper's 0.226 s/it and 8.93 GB on an RTX 4090
  caladt      bench/caladt_overhead.py on CUDA at the paper recipe (casa-monosdf and casa-sdf interleaved,
              allocator peaks): time and memory ratios, beside the paper's 4.43 -> 4.05 it/s and 8.93 -> 9.97 GB
  audit       bench/device_audit.py on CUDA (a tiny synth scene): device-less factories, host syncs per step
  extract     a short CUDA training of the cpu recipe, then `casa extract-mesh` at 512^3, timed
  precompute  `casa precompute --device cuda` (U_photo on the GPU, synthetic kappa), timed
Writes OUT/gpu_check.json and OUT/gpu_check.md (device named), and on CUDA the rows between the gpu-check markers
of docs/performance.md. With --dry-run nothing needs CUDA:
each stage's script and subcommand must exist and parse its arguments (--help), and the test
selection must collect.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import time
from pathlib import Path

from casa_plugin.experiments.stages import budget_flags

ROOT = Path(__file__).resolve().parent.parent
PAPER_S_PER_IT, PAPER_PEAK_GB = 0.226, 8.93  # the paper's figures for MonoSDF (RTX 4090): 4.43 it/s
PAPER_CASA_S_PER_IT, PAPER_CASA_PEAK_GB = 1 / 4.05, 9.97  # and for CASA-SDF: 4.05 it/s
PERFORMANCE_MD = ROOT / "docs" / "performance.md"
MARKERS = ("<!-- gpu-check:start -->", "<!-- gpu-check:end -->")
CUDA_TESTS = ["tests/test_casa_sdf.py", "-m", "not slow"]


def _casa(*args: str) -> list:
    return [sys.executable, "-m", "casa_plugin.cli", *args]


def _bench(name: str, *args: str) -> list:
    return [sys.executable, str(ROOT / "bench" / name), *args]


def stages(work: Path, steps: int) -> list:
    """(name, real command, dry-run command, time limit s) per stage."""
    data = work / "room"
    run = work / "train"
    config = run / "room" / "casa-sdf" / "run" / "config.yml"
    return [
        ("tests", [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", *CUDA_TESTS],
         [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", "--collect-only", *CUDA_TESTS], 150),
        ("data", _casa("synth", "--output", str(data), "--preset", "room", "--seed", "0", "--force"),
         _casa("synth", "--help"), 120),
        ("tiny", _casa("synth", "--output", str(work / "tiny"), "--preset", "tiny", "--seed", "0", "--force"),
         _casa("synth", "--help"), 60),
        ("tiny-caches", _casa("precompute", "--data", str(work / "tiny"), "--kappa", "synthetic", "--force"),
         _casa("precompute", "--help"), 60),
        ("paper", _bench("iteration_cost.py", "--data", str(data), "--device", "cuda", "--configs", "paper",
                         "--iters", str(steps), "--warmup", "10", "--json", str(work / "paper.json")),
         _bench("iteration_cost.py", "--help"), 420),
        ("caladt", _bench("caladt_overhead.py", "--data", str(data), "--device", "cuda", "--iters", "40",
                          "--configs", "paper", "--xi-points", "per-sample,lattice"),
         _bench("caladt_overhead.py", "--help"), 180),
        ("audit", _bench("device_audit.py", "--data", str(work / "tiny"), "--json", str(work / "audit.json")),
         _bench("device_audit.py", "--help"), 120),
        ("precompute", _casa("precompute", "--data", str(data), "--kappa", "synthetic", "--device", "cuda", "--force"),
         _casa("precompute", "--help"), 120),
        ("train-short", _casa("train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir",
                              str(run), "--", *budget_flags(300), "--machine.device-type", "cuda", "--pipeline.model.saua.schedule", "uniform"),
         _casa("train", "--help"), 120),
        ("extract", _casa("extract-mesh", "--load-config", str(config), "--resolution", "512", "--device", "cuda",
                          "--output", str(work / "mesh512.ply")),
         _casa("extract-mesh", "--help"), 120),
    ]


def _check_arguments(cmd: list) -> str:
    """Dry run: '' when the real command's arguments parse ('casa' subcommands: with the CLI's own parser;
    bench scripts: every --flag appears in the script's --help), else what is wrong."""
    if cmd[1:3] == ["-m", "casa_plugin.cli"]:
        from casa_plugin.cli import build_parser

        try:
            build_parser().parse_args(cmd[3:])
        except SystemExit:
            return f"casa {' '.join(cmd[3:5])}: the arguments do not parse"
        return ""
    if cmd[1].endswith(".py"):
        help_text = subprocess.run([sys.executable, cmd[1], "--help"], capture_output=True, text=True).stdout
        missing = [a for a in cmd[2:] if a.startswith("--") and a not in help_text]
        return f"{Path(cmd[1]).name} has no {', '.join(missing)}" if missing else ""
    return ""


def _summary(name: str, stdout: str, work: Path) -> dict:
    """The figures of a finished stage, read from its output."""
    if name == "tests":
        m = re.search(r"(\d+) passed", stdout)
        f = re.search(r"(\d+) failed", stdout)
        return {"passed": int(m.group(1)) if m else 0, "failed": int(f.group(1)) if f else 0}
    if name == "paper" and (work / "paper.json").is_file():
        res = json.loads((work / "paper.json").read_text())["results"][0]
        return {"s_per_it": res["median_s_per_it"], "peak_gb": res["peak_mem_mb"] / 1024, "gpu": res.get("gpu"),
                "vs_paper_time": res["median_s_per_it"] / PAPER_S_PER_IT,
                "vs_paper_memory": res["peak_mem_mb"] / 1024 / PAPER_PEAK_GB}
    if name == "caladt":
        m = re.findall(r"time_ratio=([\d.]+) memory_ratio=([\d.]+)", stdout)
        return {"time_ratio": float(m[-1][0]), "memory_ratio": float(m[-1][1]),
                "paper_time_ratio": 4.43 / 4.05, "paper_memory_ratio": PAPER_CASA_PEAK_GB / PAPER_PEAK_GB} if m else {}
    if name == "audit":
        m = re.search(r"device-less tensor factories in casa_plugin: (\d+); host syncs per step \(non-logging\): "
                      r"(\d+); bf16 autocast step: (\w+)", stdout)
        return {"K": int(m.group(1)), "S": int(m.group(2)), "bf16": m.group(3)} if m else {}
    return {}


def performance_rows(report: dict) -> str:
    """The CUDA rows of docs/performance.md, from a real (not dry) run."""
    lines = [MARKERS[0], f"Measured by `bash bench/gpu_check.sh` on {report['device']}, torch {report['torch']}:", "",
             "| stage | ok | seconds | figures |", "|---|---|---|---|"]
    for rec in report["stages"]:
        figures = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in rec.items()
                            if k not in ("stage", "ok", "returncode", "seconds", "command", "tail"))
        lines.append(f"| {rec['stage']} | {'yes' if rec['ok'] else 'NO'} | {rec['seconds']} | {figures} |")
    lines.append(MARKERS[1])
    return "\n".join(lines)


def write_performance_rows(report: dict, path: Path = PERFORMANCE_MD) -> bool:
    """Replace the text between the gpu-check markers of ``path``; False when the markers are missing."""
    text = path.read_text()
    start, end = text.find(MARKERS[0]), text.find(MARKERS[1])
    if start < 0 or end < start:
        return False
    path.write_text(text[:start] + performance_rows(report) + text[end + len(MARKERS[1]):])
    return True


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--out", type=Path, default=ROOT / "docs" / "results" / "gpu_check")
    parser.add_argument("--work", type=Path, default=None, help="scratch folder (default: OUT/work)")
    parser.add_argument("--steps", type=int, default=2000, help="paper-recipe steps (default: %(default)s)")
    parser.add_argument("--dry-run", action="store_true", help="check that every stage's command exists and parses")
    args = parser.parse_args()
    import torch

    if not args.dry_run and not torch.cuda.is_available():
        print("gpu_check: no CUDA device here; run with --dry-run to check the script", file=sys.stderr)
        return 2
    args.out.mkdir(parents=True, exist_ok=True)
    work = args.work or args.out / "work"
    work.mkdir(parents=True, exist_ok=True)
    env = dict(os.environ, CASA_TEST_DEVICE="cuda", PYTHONPATH=str(ROOT))
    device = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "none (dry run)"
    report = {"device": device, "torch": torch.__version__, "dry_run": args.dry_run, "stages": []}
    for name, real, dry, limit in stages(work, args.steps):
        cmd = dry if args.dry_run else real
        start = time.time()
        if args.dry_run:
            problem = _check_arguments(real)
            if problem:
                report["stages"].append({"stage": name, "ok": False, "returncode": "bad arguments", "seconds": 0.0,
                                         "command": " ".join(["python", *real[1:]]), "tail": problem})
                print(f"gpu_check: {name}: FAILED ({problem})", flush=True)
                continue
        try:
            out = subprocess.run(cmd, cwd=ROOT, env=env, capture_output=True, text=True, timeout=limit)
            code, stdout = out.returncode, out.stdout + out.stderr
        except subprocess.TimeoutExpired as err:
            code, stdout = "timeout", (err.stdout or b"").decode(errors="replace") if isinstance(err.stdout, bytes) \
                else (err.stdout or "")
        rec = {"stage": name, "ok": code == 0, "returncode": code, "seconds": round(time.time() - start, 1),
               "command": " ".join(["python", *cmd[1:]])}
        if code == 0 and not args.dry_run:
            rec.update(_summary(name, stdout, work))
        if code != 0:
            rec["tail"] = stdout[-1500:]
        report["stages"].append(rec)
        print(f"gpu_check: {name}: {'ok' if rec['ok'] else 'FAILED'} ({rec['seconds']} s)", flush=True)
    (args.out / "gpu_check.json").write_text(json.dumps(report, indent=2))
    lines = [f"# GPU check{' (dry run)' if args.dry_run else ''}", "", f"Device: {device}, torch {torch.__version__}.",
             "Reproduce: `bash bench/gpu_check.sh`.", "", "| stage | ok | seconds | figures |", "|---|---|---|---|"]
    for rec in report["stages"]:
        figures = ", ".join(f"{k} {v:.3f}" if isinstance(v, float) else f"{k} {v}" for k, v in rec.items()
                            if k not in ("stage", "ok", "returncode", "seconds", "command", "tail"))
        lines.append(f"| {rec['stage']} | {'yes' if rec['ok'] else 'NO'} | {rec['seconds']} | {figures} |")
    lines += ["", f"Paper (RTX 4090), paper recipe: MonoSDF {PAPER_S_PER_IT} s/it (4.43 it/s), {PAPER_PEAK_GB} GB "
              f"peak; CASA-SDF 4.05 it/s, {PAPER_CASA_PEAK_GB} GB."]
    (args.out / "gpu_check.md").write_text("\n".join(lines) + "\n")
    if not args.dry_run and not write_performance_rows(report):
        print(f"gpu_check: no gpu-check markers in {PERFORMANCE_MD}; its CUDA rows were not written", flush=True)
    return 0 if all(r["ok"] for r in report["stages"]) else 1


if __name__ == "__main__":
    sys.exit(main())
