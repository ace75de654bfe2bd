"""Seconds per iteration and peak memory of casa-monosdf: the baseline of every overhead goal.

    .venv/bin/python bench/iteration_cost.py [--data DIR] [--iters 10] [--warmup 3] [--device cpu|cuda]
    .venv/bin/python bench/iteration_cost.py --baseline-rev REV [--configs cpu] [--iters 20]

Configurations (each in its own subprocess, so peak memory is its own):
  cpu            the `cpu` recipe (configs/cpu.toml) as is
  paper-128rays  the paper architecture (8x256 MLP, 4x256 colour MLP, 64+64 samples) with 128 rays
  paper          the paper recipe as is (1024 rays: the GPU check; not in the default set)
Per configuration: median (and IQR) of >= 10 iterations after warm-up, measured with the
same step as nerfstudio's trainer (casa_plugin.ns.harness), and peak memory: CUDA
max_memory_allocated on a GPU; on CPU the growth of the process's peak RSS over its RSS
after setup (what training adds on top of the loaded libraries and data).
Without --data, the `room` synthetic scene (seed 0) is generated into a temporary folder.

--baseline-rev REV compares the working tree with git revision REV in ONE run: REV is checked
out into a temporary `git worktree` (removed afterwards), one worker process per tree builds
the same configuration (each imports `casa_plugin` from its own tree), and the parent steps
them in turn, the same seeded step on both, alternating which goes first, so that the load of
a shared machine falls on both alike. Reported per tree: median s/it and samples per second
(rays x (uniform + importance samples) per step / s per step); the last line is
`speedup=X`, the working tree's samples per second over REV's.

--peer host-neus compares casa-monosdf with nerfstudio 1.1.5's own surface model at the same
configuration, in ONE run: a worker builds the configuration's casa-monosdf, another the host's
``NeuSModel`` + ``SDFField`` (the classes themselves, constructed from the same settings: the same
MLPs, rays, samples, sampler, losses but casa's monocular priors, and the hash grid, when the
configuration has one, as nerfstudio's ``HashEncoding(implementation="torch")``: what patch 0001 builds
without tinycudann), on the same datamanager, stepped in turn as above. The last line is
`ratio=X`, casa-monosdf's samples per second over the host's. --threads sets both workers' torch threads.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Optional


CONFIGS = {
    "cpu": ("cpu", []),
    "paper": ("paper", []),
    "paper-128rays": ("paper", ["--pipeline.datamanager.train-num-rays-per-batch", "128"]),
    "thin": ("thin", []),
}


def _stages():
    """The package's config builders (``trainer_argv``, ``build_config``) of the imported tree."""
    import importlib

    try:
        return importlib.import_module("casa_plugin.experiments.stages")
    except ImportError:  # a baseline revision from before the experiments layer kept them in the CLI module
        return importlib.import_module("casa_plugin.cli.train")


def build_harness(name: str, data: str, device: str, model: str = "casa-monosdf"):
    """(config, harness) of configuration ``name`` on ``data``, seeded 0; ``model`` 'host-neus' swaps in the host's
    NeuSModel + SDFField built from the same settings (:func:`host_neus_config`)."""
    from casa_plugin.ns.harness import Harness

    stages = _stages()
    recipe, flags = CONFIGS[name]
    argv = stages.trainer_argv("casa-monosdf", recipe, Path(data), Path(tempfile.mkdtemp()), "bench", "run",
                               flags + ["--machine.device-type", device])
    config = stages.build_config("casa-monosdf", argv)
    if model == "host-neus":
        from casa_plugin.ns.model import _offline_lpips

        config = host_neus_config(config)
        with _offline_lpips(None):  # the host's LPIPS constructor would download AlexNet (patch 0003); no step uses it
            return config, Harness(config, device=device, seed=0)
    return config, Harness(config, device=device, seed=0)


def host_neus_config(config):
    """The trainer config with nerfstudio's own NeuSModelConfig / SDFFieldConfig in place of casa-monosdf's, every
    setting the host's classes have copied over; the host field's hash grid (when used) is nerfstudio's torch
    ``HashEncoding`` (what patch 0001 builds without tinycudann), installed for the field's construction."""
    import dataclasses

    from nerfstudio.fields.sdf_field import SDFFieldConfig
    from nerfstudio.models.neus import NeuSModelConfig

    def host(cls, ours):
        names = {f.name for f in dataclasses.fields(cls) if f.init and f.name != "_target"}
        return cls(**{n: getattr(ours, n) for n in names if hasattr(ours, n)})

    model = host(NeuSModelConfig, config.pipeline.model)
    model.sdf_field = host(SDFFieldConfig, config.pipeline.model.sdf_field)
    config.pipeline.model = model
    config.optimizers = dict(config.optimizers)
    config.optimizers.setdefault("field_background", config.optimizers["fields"])  # the host's frozen placeholder
    _install_torch_hash_encoding()
    return config


def _install_torch_hash_encoding() -> None:
    """nerfstudio's SDFField builds ``tcnn.Encoding(n_input_dims, encoding_config)``; without tinycudann, give it
    nerfstudio's own torch HashEncoding with the same levels, resolutions and table size (patch 0001's fix)."""
    import types

    import torch
    from nerfstudio.field_components.encodings import HashEncoding
    from nerfstudio.fields import sdf_field
    from nerfstudio.utils.external import TCNN_EXISTS

    if TCNN_EXISTS:  # the host's own tcnn grid
        return

    class TorchEncoding(torch.nn.Module):
        def __init__(self, n_input_dims: int, encoding_config: dict) -> None:
            super().__init__()
            levels, base = encoding_config["n_levels"], encoding_config["base_resolution"]
            max_res = int(round(base * encoding_config["per_level_scale"] ** (levels - 1)))
            self.grid = HashEncoding(num_levels=levels, min_res=base, max_res=max_res,
                                     log2_hashmap_size=encoding_config["log2_hashmap_size"],
                                     features_per_level=encoding_config["n_features_per_level"],
                                     implementation="torch")
            self.n_output_dims = self.grid.get_out_dim()

        def forward(self, x):
            return self.grid(x)

    sdf_field.tcnn = types.SimpleNamespace(Encoding=TorchEncoding)


def samples_per_step(config) -> int:
    """Ray samples the field renders per training step: rays x (uniform + importance samples)."""
    model = config.pipeline.model
    return config.pipeline.datamanager.train_num_rays_per_batch * (model.num_samples + model.num_samples_importance)


def measure(name: str, data: str, iters: int, warmup: int, device: str) -> dict:
    import torch

    from casa_plugin.experiments.benchmarks import rss_mb, timed_step

    recipe, flags = CONFIGS[name]
    config, harness = build_harness(name, data, device)
    rss_setup = rss_mb()
    if device == "cuda":
        torch.cuda.reset_peak_memory_stats()
    times = []
    for step in range(warmup + iters):
        elapsed = timed_step(harness, step, device)
        if step >= warmup:
            times.append(elapsed)
    peak_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    quart = statistics.quantiles(times, n=4)
    result = {"config": name, "recipe": recipe, "extra_flags": flags, "iters": iters, "warmup": warmup,
              "median_s_per_it": statistics.median(times), "iqr_s": [quart[0], quart[2]],
              "rays_per_batch": config.pipeline.datamanager.train_num_rays_per_batch, "device": device,
              "torch_threads": torch.get_num_threads()}
    if device == "cuda":
        result["peak_mem_mb"] = torch.cuda.max_memory_allocated() / 2**20
        result["gpu"] = torch.cuda.get_device_name()
    else:
        result["peak_mem_mb"] = peak_rss - rss_setup
        result["peak_rss_mb"] = peak_rss
    return result


def _working_tree_timed_step():
    """The working tree's ``casa_plugin.experiments.benchmarks.timed_step``, loaded by file path.

    A worker of a baseline revision imports that revision's package, which may predate the
    benchmarks module; the timing function itself (standard library at import, the harness of
    whichever package is imported when it runs) is then the same for both trees."""
    import importlib.util

    path = Path(__file__).resolve().parents[1] / "casa_plugin" / "experiments" / "benchmarks.py"
    spec = importlib.util.spec_from_file_location("_casa_working_tree_benchmarks", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.timed_step


def worker(name: str, data: str, device: str, model: str = "casa-monosdf") -> int:
    """Step on request: reads `step K` lines on stdin, answers `TIME seconds`; `quit` ends it.

    Imports nothing of the package but the harness and the config builders, which every compared
    revision has."""
    import torch

    import casa_plugin

    config, harness = build_harness(name, data, device, model)
    timed_step = _working_tree_timed_step()
    info = {"package": str(Path(casa_plugin.__file__).resolve().parent), "torch_threads": torch.get_num_threads(),
            "model": type(harness.pipeline.model).__module__ + "." + type(harness.pipeline.model).__name__,
            "field": type(harness.pipeline.model.field).__module__ + "." + type(harness.pipeline.model.field).__name__,
            "samples_per_step": samples_per_step(config),
            "rays_per_batch": config.pipeline.datamanager.train_num_rays_per_batch}
    print("READY " + json.dumps(info), flush=True)
    for line in sys.stdin:
        words = line.split()
        if not words or words[0] == "quit":
            break
        print(f"TIME {timed_step(harness, int(words[1]), device)!r}", flush=True)
    return 0


class _Worker:
    """A ``worker`` subprocess importing ``casa_plugin`` from ``root``."""

    def __init__(self, root: Path, name: str, data: Path, device: str, model: str = "casa-monosdf",
                 threads: Optional[int] = None) -> None:
        env = dict(os.environ, PYTHONPATH=str(root) + os.pathsep + os.environ.get("PYTHONPATH", ""))
        if threads:
            env.update(OMP_NUM_THREADS=str(threads), MKL_NUM_THREADS=str(threads))
        self.proc = subprocess.Popen([sys.executable, __file__, "--_worker", name, "--_model", model, "--data",
                                      str(data), "--device", device], cwd=root, env=env, stdin=subprocess.PIPE,
                                     stdout=subprocess.PIPE, text=True)
        self.info = json.loads(self._expect("READY "))
        if Path(self.info["package"]) != (root / "casa_plugin").resolve():
            raise RuntimeError(f"worker for {root} imported casa_plugin from {self.info['package']}")

    def _expect(self, prefix: str) -> str:
        for line in self.proc.stdout:
            if line.startswith(prefix):
                return line[len(prefix):].strip()
        raise RuntimeError(f"worker exited (status {self.proc.wait()}) before answering {prefix.strip()}")

    def step(self, step: int) -> float:
        self.proc.stdin.write(f"step {step}\n")
        self.proc.stdin.flush()
        return float(self._expect("TIME "))

    def close(self) -> None:
        if self.proc.poll() is None:
            self.proc.stdin.write("quit\n")
            self.proc.stdin.close()
            self.proc.wait()


def _alternate(workers: dict, iters: int, warmup: int) -> dict:
    """Step the two workers alternately (their order swapped every step), the same seeded step on both; the
    seconds of each step after ``warmup``, per worker."""
    keys = list(workers)
    times = {key: [] for key in keys}
    for step in range(warmup + iters):
        for key in (keys if step % 2 == 0 else keys[::-1]):
            elapsed = workers[key].step(step)
            if step >= warmup:
                times[key].append(elapsed)
    return times


def _summaries(workers: dict, times: dict) -> dict:
    """Median and quartiles of each worker's step time, and its samples per second."""
    out = {}
    for key, w in workers.items():
        med = statistics.median(times[key])
        quart = statistics.quantiles(times[key], n=4)
        out[key] = {"median_s_per_it": med, "iqr_s": [quart[0], quart[2]],
                    "samples_per_s": w.info["samples_per_step"] / med, **w.info}
    return out


def compare(rev: str, name: str, data: Path, iters: int, warmup: int, device: str) -> dict:
    """Working tree vs revision ``rev``, stepped alternately in one run (see the module docstring)."""
    repo = Path(__file__).resolve().parents[1]
    commit = subprocess.run(["git", "rev-parse", "--verify", rev + "^{commit}"], cwd=repo, check=True,
                            capture_output=True, text=True).stdout.strip()
    tmp = Path(tempfile.mkdtemp(prefix="casa-baseline-"))
    tree = tmp / "tree"
    subprocess.run(["git", "worktree", "add", "--detach", str(tree), commit], cwd=repo, check=True,
                   capture_output=True, text=True)
    workers = {}
    try:
        workers["baseline"] = _Worker(tree, name, data, device)
        workers["current"] = _Worker(repo, name, data, device)
        times = _alternate(workers, iters, warmup)
    finally:
        for w in workers.values():
            w.close()
        subprocess.run(["git", "worktree", "remove", "--force", str(tree)], cwd=repo, capture_output=True)
        import shutil

        shutil.rmtree(tmp, ignore_errors=True)
    result = {"config": name, "baseline_rev": rev, "baseline_commit": commit, "iters": iters, "warmup": warmup,
              **_summaries(workers, times)}
    result["speedup"] = result["current"]["samples_per_s"] / result["baseline"]["samples_per_s"]
    return result


def compare_peer(name: str, data: Path, iters: int, warmup: int, device: str, threads: Optional[int]) -> dict:
    """casa-monosdf against the host's NeuSModel + SDFField at configuration ``name``, stepped alternately."""
    repo = Path(__file__).resolve().parents[1]
    workers = {}
    try:
        workers["host"] = _Worker(repo, name, data, device, "host-neus", threads)
        workers["casa"] = _Worker(repo, name, data, device, "casa-monosdf", threads)
        times = _alternate(workers, iters, warmup)
    finally:
        for w in workers.values():
            w.close()
    result = {"config": name, "iters": iters, "warmup": warmup, **_summaries(workers, times)}
    result["ratio"] = result["casa"]["samples_per_s"] / result["host"]["samples_per_s"]
    return result


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path)
    parser.add_argument("--iters", type=int, default=10)
    parser.add_argument("--warmup", type=int, default=3)
    parser.add_argument("--device", default=None)
    parser.add_argument("--configs", default="cpu,paper-128rays", help=f"comma-separated, of {', '.join(CONFIGS)}")
    parser.add_argument("--json", type=Path, help="also write the results here")
    parser.add_argument("--baseline-rev", help="compare with this git revision, interleaved in one run")
    parser.add_argument("--peer", choices=["host-neus"], help="compare with nerfstudio's own NeuS, interleaved")
    parser.add_argument("--threads", default=None, help="comma-separated torch thread counts for --peer (e.g. 1,2)")
    parser.add_argument("--_model", default="casa-monosdf", help=argparse.SUPPRESS)
    parser.add_argument("--_one", help=argparse.SUPPRESS)
    parser.add_argument("--_worker", help=argparse.SUPPRESS)
    args = parser.parse_args()
    device = args.device or ("cuda" if __import__("torch").cuda.is_available() else "cpu")
    if args._worker:
        return worker(args._worker, str(args.data), device, args._model)
    if args._one:
        print("RESULT " + json.dumps(measure(args._one, str(args.data), args.iters, args.warmup, device)))
        return 0
    if args.iters < 10:
        parser.error("--iters must be >= 10 (median of at least 10 iterations)")
    from casa_plugin.experiments.benchmarks import machine, room_data

    data = room_data(args.data)
    print(f"machine: {machine()}  device: {device}")
    if args.peer:
        results = []
        for threads in (args.threads.split(",") if args.threads else [None]):
            for name in args.configs.split(","):
                res = compare_peer(name, data, args.iters, args.warmup, device, int(threads) if threads else None)
                results.append(res)
                for key in ("host", "casa"):
                    r = res[key]
                    print(f"{name:14s} {r['model']:48s} median {r['median_s_per_it']:.3f} s/it (IQR {r['iqr_s'][0]:.3f}-"
                          f"{r['iqr_s'][1]:.3f})  {r['samples_per_s']:8.0f} samples/s  ({r['torch_threads']} threads)",
                          flush=True)
                print(f"{name:14s} ratio={res['ratio']:.3f} (casa-monosdf / host NeuS, {res['casa']['torch_threads']} "
                      "threads)", flush=True)
        if args.json:
            args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
        print(" ".join(f"ratio={r['ratio']:.3f}" for r in results))
        return 0
    if args.baseline_rev:
        results = []
        for name in args.configs.split(","):
            res = compare(args.baseline_rev, name, data, args.iters, args.warmup, device)
            results.append(res)
            for key in ("baseline", "current"):
                r = res[key]
                label = f"{args.baseline_rev} ({res['baseline_commit'][:7]})" if key == "baseline" else "working tree"
                print(f"{name:14s} {label:22s} median {r['median_s_per_it']:.3f} s/it (IQR {r['iqr_s'][0]:.3f}-"
                      f"{r['iqr_s'][1]:.3f})  {r['samples_per_s']:8.0f} samples/s  ({r['torch_threads']} threads)",
                      flush=True)
        if args.json:
            args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
        print(" ".join(f"speedup={r['speedup']:.3f}" for r in results))
        return 0
    results = []
    for name in args.configs.split(","):
        cmd = [sys.executable, __file__, "--_one", name, "--data", str(data), "--iters", str(args.iters),
               "--warmup", str(args.warmup), "--device", device]
        out = subprocess.run(cmd, capture_output=True, text=True)
        lines = [l for l in out.stdout.splitlines() if l.startswith("RESULT ")]
        if out.returncode != 0 or not lines:
            print(f"{name}: FAILED\n{out.stderr[-2000:]}")
            return 1
        res = json.loads(lines[-1][len("RESULT "):])
        results.append(res)
        print(f"{name:14s} rays={res['rays_per_batch']:5d}  median {res['median_s_per_it']:.3f} s/it "
              f"(IQR {res['iqr_s'][0]:.3f}-{res['iqr_s'][1]:.3f})  peak mem +{res['peak_mem_mb']:.0f} MB", flush=True)
    if args.json:
        args.json.write_text(json.dumps({"machine": machine(), "results": results}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
