"""Helpers the benchmarks (``bench/``) share: the machine line, the process's resident memory, the
`room` scene on demand and one timed training step."""

from __future__ import annotations

import os
import platform
import time
from pathlib import Path
from typing import Dict, List, Tuple


def machine() -> str:
    """CPU model, cores, platform, torch threads, GPU (if any) and the load average now."""
    import torch

    cpu = platform.processor() or platform.machine()
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    gpu = torch.cuda.get_device_name(0) if torch.cuda.is_available() else "no GPU"
    load = os.getloadavg()[0] if hasattr(os, "getloadavg") else float("nan")
    return (f"{cpu}, {os.cpu_count()} cores, {gpu}, torch {torch.__version__} "
            f"({torch.get_num_threads()} threads), {platform.platform()}, load average {load:.2f}")


def rss_mb() -> float:
    """Current resident set size of this process in MiB (Linux)."""
    with open("/proc/self/statm") as handle:
        return int(handle.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20


def room_data(data=None) -> Path:
    """``data``, or (when None) the synthetic `room` scene (seed 0) generated into a temporary folder."""
    import tempfile

    if data is not None:
        return Path(data)
    from casa_plugin.synth import generate_dataset

    root = Path(tempfile.mkdtemp()) / "room"
    generate_dataset(root, preset="room", seed=0, verbose=False)
    return root


def timed_step(harness, step: int, device: str) -> float:
    """Seconds of one harness training step, seeded by ``step`` (same batches across methods), CUDA-synchronised."""
    import torch

    from casa_plugin.ns.harness import seed_everything

    seed_everything(step)
    if device == "cuda":
        torch.cuda.synchronize()
    start = time.perf_counter()
    harness.step(step)
    if device == "cuda":
        torch.cuda.synchronize()
    return time.perf_counter() - start


def add_timing_arguments(parser, configs: str, iters: int = 20, warmup: int = 3) -> None:
    """The flags every timing benchmark takes: --data (default: the `room` scene), --iters, --warmup,
    --device (default: cuda when present) and --configs (comma-separated configuration names)."""
    parser.add_argument("--data", type=Path)
    parser.add_argument("--iters", type=int, default=iters)
    parser.add_argument("--warmup", type=int, default=warmup)
    parser.add_argument("--device", default=None)
    parser.add_argument("--configs", default=configs)


def interleaved_steps(harnesses: Dict[str, object], iters: int, warmup: int, device: str, first_step: int = 1
                      ) -> Tuple[Dict[str, List[float]], Dict[str, float]]:
    """Step every harness once per step, in turn, on the same seeds (machine noise hits all alike), steps
    ``first_step``, ``first_step + 1``, ...: the seconds of each step after ``warmup`` per harness, and (CUDA) each
    one's peak allocated MiB."""
    import torch

    times: Dict[str, List[float]] = {name: [] for name in harnesses}
    peaks = {name: 0.0 for name in harnesses}
    for step in range(first_step, first_step + warmup + iters):
        for name, harness in harnesses.items():
            if device == "cuda":
                torch.cuda.reset_peak_memory_stats()
            elapsed = timed_step(harness, step, device)
            if device == "cuda":
                peaks[name] = max(peaks[name], torch.cuda.max_memory_allocated() / 2**20)
            if step >= first_step + warmup:
                times[name].append(elapsed)
    return times, peaks
