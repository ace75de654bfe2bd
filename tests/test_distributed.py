"""casa-sdf under nerfstudio's multi-process training (torch.distributed, DDP), 2 ranks on CPU (gloo).

One run, 20 steps of casa-sdf on `tiny` WITH the SAUA caches and the annealing schedule (CALADT's
gate opens at tau_0 = 0.3 during the run), two processes with one torch thread each. Each rank
builds its trainer exactly as nerfstudio's ``train_loop`` does (seed + rank, ``config.setup``,
``setup``, ``train``) inside a gloo process group set up as nerfstudio's ``_distributed_worker``
does; a test-only training callback records, per step, tau, CALADT's gate, the mean SAUA weight, a
digest of the rays the rank drew, of the gradients and of the parameters after the optimiser step,
and, once, the SAUA maps the datamanager holds and how often the cache was loaded. Then:

* the run exits 0 and rank 0 (only) wrote the checkpoint, which holds the ranks' final parameters;
* the ranks agree on tau (= step / max-num-iterations) at every step, and on the gate;
* they hold the same U_sem / U_photo maps, and those are the cache's files, frame by frame;
* they drew different rays (so the agreement below is not trivial) and still have identical
  gradients (all-reduced) and identical parameters after every step, which do change;
* each rank loaded the SAUA cache exactly once.

The launcher here replaces nerfstudio's ``_distributed_worker`` only because that one asserts that
CUDA is available even for gloo (see patches/0006-distributed-cpu-gloo.patch); the model wrap is the
casa pipeline's (``casa_plugin.ns.pipeline``), which is what makes DDP accept a CPU model.
"""

from __future__ import annotations

import hashlib
import json
import os
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

WORLD_SIZE = 2
STEPS = 20
#: the run takes ~40 s on 2 busy cores
TIMEOUT_S = 900

#: the run: written to a file so that the spawned ranks import it as their __main__ (its top level
#: holds only definitions); every rank writes rank<N>.json into the probe folder
RUNNER = r'''
import hashlib, json, os, socket, sys
from pathlib import Path


def _digest(tensors):
    h = hashlib.sha1()
    for t in tensors:
        h.update(t.detach().cpu().contiguous().numpy().tobytes())
    return h.hexdigest()


def _worker(local_rank, world_size, dist_url, config, probe_dir, data_dir):
    import torch
    import torch.distributed as dist
    from torch.nn.parallel import DistributedDataParallel as DDP

    import casa_plugin.saua.cache as saua_cache
    from nerfstudio.engine.callbacks import TrainingCallback, TrainingCallbackLocation
    from nerfstudio.scripts.train import _set_random_seed
    from nerfstudio.utils import comms

    loads = []
    real_load = saua_cache.load_uncertainty_cache

    def counting_load(*args, **kwargs):
        loads.append(1)
        return real_load(*args, **kwargs)

    saua_cache.load_uncertainty_cache = counting_load  # the datamanager imports it when it loads
    saves = []
    real_save = torch.save

    def recording_save(obj, f, *args, **kwargs):
        saves.append(Path(getattr(f, "name", f)).name)
        return real_save(obj, f, *args, **kwargs)

    torch.save = recording_save  # what this rank's trainer writes (checkpoints)

    # nerfstudio's _distributed_worker, less its CUDA assertions
    dist.init_process_group(backend="gloo", init_method=dist_url, world_size=world_size, rank=local_rank)
    comms.LOCAL_PROCESS_GROUP = dist.new_group(list(range(world_size)))

    # nerfstudio's train_loop, with a recording callback added after setup
    _set_random_seed(config.machine.seed + local_rank)
    trainer = config.setup(local_rank=local_rank, world_size=world_size)
    trainer.setup()
    pipeline = trainer.pipeline
    model = pipeline.model
    datamanager = pipeline.datamanager
    steps, rays, guided = [], {}, {}
    real_next_train = datamanager.next_train

    def next_train(step):
        ray_bundle, batch = real_next_train(step)
        rays[step] = _digest([batch["indices"]])
        sampler = datamanager.train_pixel_sampler
        guided[step] = {"weights": "rgb_weight" in batch, "high_u": sampler.last_high_u,
                        "maps": sampler.guide_maps is not None}
        return ray_bundle, batch

    datamanager.next_train = next_train

    def record(step):
        params = sorted(model.named_parameters())
        weights = getattr(model, "last_prior_weights", None)
        steps.append({
            "step": step, "tau": model.field.progress, "gate": float(model.field.gate), "rays": rays.get(step),
            "guided": guided.get(step),
            "w_prior_mean": None if weights is None else float(weights.mean()),
            "params": _digest([p for _, p in params]),
            "grads": _digest([p.grad for _, p in params if p.grad is not None]),
        })

    trainer.callbacks.append(TrainingCallback([TrainingCallbackLocation.AFTER_TRAIN_ITERATION], record,
                                              update_every_num_iters=1))
    trainer.train()

    maps = datamanager.train_maps()
    names = [str(Path(f).resolve().relative_to(Path(data_dir).resolve()))
             for f in datamanager.train_dataparser_outputs.image_filenames]
    frames = {key: {name: _digest([m[i]]) for i, name in enumerate(names)} for key, m in maps.items()}
    record_ = {
        "rank": local_rank, "world_size": world_size, "ddp": isinstance(pipeline._model, DDP),
        "loads": len(loads), "saves": saves, "steps": steps, "frames": frames,
        "maps": _digest([datamanager._maps[k] for k in sorted(datamanager._maps)]),
        "lambda_base": model.lambda_base, "prior_mass": model.prior_mass_record["prior_mass"],
        "xi": model.field.xi_statistics(), "total_steps": model.total_steps, "checkpoint_dir": str(trainer.checkpoint_dir), "pid": os.getpid(),
    }
    (Path(probe_dir) / f"rank{local_rank}.json").write_text(json.dumps(record_, indent=1))
    comms.synchronize()
    dist.destroy_process_group()


def main(data_dir, out_dir, probe_dir, steps, world_size):
    import torch.multiprocessing as mp

    from casa_plugin.cli.train import build_config, trainer_argv

    flags = ["--machine.device-type", "cpu", "--machine.num-devices", str(world_size),
             "--max-num-iterations", str(steps), "--steps-per-save", "10",
             "--steps-per-eval-batch", "10", "--steps-per-eval-image", "100000",
             "--steps-per-eval-all-images", "100000",
             "--pipeline.datamanager.train-num-rays-per-batch", "64",
             "--pipeline.datamanager.eval-num-rays-per-batch", "64",
             "--pipeline.model.num-samples", "16", "--pipeline.model.num-samples-importance", "16",
             "--pipeline.datamanager.uncertainty", "on",
             "--pipeline.model.saua.schedule", "annealing", "--pipeline.model.saua.lambda-base", "0.1",
             # uncertainty-guided rays (its unbiased form) under multi-process training
             "--pipeline.datamanager.pixel-sampler.guide", "uncertainty",
             "--pipeline.datamanager.pixel-sampler.importance-weights", "True"]
    argv = trainer_argv("casa-sdf", "cpu", Path(data_dir), Path(out_dir), "tiny", "ddp", flags)
    config = build_config("casa-sdf", argv)
    config.set_timestamp()
    config.save_config()
    sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
    sock.bind(("127.0.0.1", 0))
    port = sock.getsockname()[1]
    sock.close()
    mp.spawn(_worker, nprocs=world_size, join=True,
             args=(world_size, f"tcp://127.0.0.1:{port}", config, probe_dir, data_dir))


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4]), int(sys.argv[5]))
'''


@pytest.fixture(scope="module")
def ddp_run(tiny_with_caches, tmp_path_factory):
    """The 2-rank run: (process, probe records by rank, output folder)."""
    tmp = tmp_path_factory.mktemp("ddp")
    script, probes, out = tmp / "ddp_run.py", tmp / "probes", tmp / "out"
    probes.mkdir()
    script.write_text(RUNNER)
    env = dict(os.environ, OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg")
    cmd = [sys.executable, str(script), str(tiny_with_caches), str(out), str(probes), str(STEPS), str(WORLD_SIZE)]
    # its own session: on a timeout the launcher and both ranks (its children) are stopped together
    popen = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
                             start_new_session=True)
    try:
        stdout, stderr = popen.communicate(timeout=TIMEOUT_S)
    except subprocess.TimeoutExpired:
        os.killpg(popen.pid, signal.SIGKILL)
        stdout, stderr = popen.communicate()
        stderr += f"\n(killed after {TIMEOUT_S} s)"
    proc = subprocess.CompletedProcess(cmd, popen.returncode, stdout, stderr)
    records = {int(p.stem[4:]): json.loads(p.read_text()) for p in probes.glob("rank*.json")}
    return proc, records, out


def _tail(proc) -> str:
    return f"exit {proc.returncode}\n--- stdout ---\n{proc.stdout[-4000:]}\n--- stderr ---\n{proc.stderr[-6000:]}"


@pytest.mark.slow
def test_two_rank_gloo_run_succeeds_and_rank0_writes_the_checkpoint(ddp_run):
    import torch

    from casa_plugin.ns.checkpoint import load_state

    proc, records, out = ddp_run
    assert proc.returncode == 0, _tail(proc)
    assert sorted(records) == list(range(WORLD_SIZE)), _tail(proc)
    for rank, rec in records.items():
        assert rec["world_size"] == WORLD_SIZE and rec["ddp"], rec  # really wrapped by DDP
        assert [s["step"] for s in rec["steps"]] == list(range(STEPS))
    assert records[0]["pid"] != records[1]["pid"]
    ckpt_dir = Path(records[0]["checkpoint_dir"])
    assert ckpt_dir.is_relative_to(out)
    # rank 0 wrote both checkpoints (step 10 and the last), each through a temporary file; rank 1 none
    pid = records[0]["pid"]
    assert records[0]["saves"] == [f".step-{s:09d}.ckpt.tmp-{pid}" for s in (10, STEPS - 1)], records[0]["saves"]
    assert records[1]["saves"] == []
    files = sorted(p.name for p in ckpt_dir.iterdir())
    # the last one (nerfstudio keeps only the latest), by rank 0 only: no temporary file of either rank
    assert files == [f"step-{STEPS - 1:09d}.ckpt"], files
    state = load_state(ckpt_dir / files[-1])
    assert state["step"] == STEPS - 1
    params = {k: v for k, v in state["pipeline"].items() if k.startswith("_model.module.")}
    assert params, sorted(state["pipeline"])[:5]  # the DDP-wrapped model's state
    # the checkpoint holds the parameters both ranks ended with
    config_path = ckpt_dir.parent / "config.yml"
    from casa_plugin.ns.run_reader import load_run

    run = load_run(config_path, device="cpu")
    assert run.step == STEPS - 1 and run.finished
    model = run.pipeline.model
    h = hashlib.sha1()
    for _, p in sorted(model.named_parameters()):
        h.update(p.detach().contiguous().numpy().tobytes())
    assert h.hexdigest() == records[0]["steps"][-1]["params"] == records[1]["steps"][-1]["params"]
    assert all(torch.isfinite(v).all() for v in params.values() if v.is_floating_point())
    # the run folder's own files come from rank 0 too: CALADT's xi statistics are rank 0's samples
    run_dir = ckpt_dir.parent
    xi = json.loads((run_dir / "caladt_xi.json").read_text())
    assert xi["step"] == STEPS - 1 and xi["near_surface_samples"] == records[0]["xi"]["near_surface_samples"]
    assert xi["xi_mean"] == pytest.approx(records[0]["xi"]["xi_mean"], rel=1e-12)
    mass = json.loads((run_dir / "saua_mass.json").read_text())
    assert mass["prior_mass"] == pytest.approx(records[0]["prior_mass"], rel=1e-12)


@pytest.mark.slow
def test_ranks_agree_on_tau_and_the_gate_at_every_step(ddp_run):
    proc, records, _ = ddp_run
    assert proc.returncode == 0, _tail(proc)
    r0, r1 = records[0], records[1]
    assert r0["total_steps"] == r1["total_steps"] == STEPS
    for a, b in zip(r0["steps"], r1["steps"]):
        assert a["tau"] == b["tau"] == pytest.approx(a["step"] / STEPS), (a, b)
        assert a["gate"] == b["gate"]
    gates = [s["gate"] for s in r0["steps"]]
    assert gates[0] == 0.0 and gates[-1] > 0.0  # CALADT's gate opened during the run, on both ranks
    # the annealing weight decays with tau (lambda_base = 0.1 at tau = 0), on every rank
    for rec in (r0, r1):
        w = [s["w_prior_mean"] for s in rec["steps"]]
        assert all(x is not None and 0.0 < x <= 0.1 + 1e-6 for x in w), w
        assert w[-1] < w[0]


@pytest.mark.slow
def test_ranks_hold_the_same_cached_saua_maps(ddp_run, tiny_with_caches):
    from casa_plugin.saua.cache import read_manifest

    proc, records, _ = ddp_run
    assert proc.returncode == 0, _tail(proc)
    r0, r1 = records[0], records[1]
    assert r0["maps"] == r1["maps"]
    assert r0["frames"] == r1["frames"]
    assert r0["lambda_base"] == r1["lambda_base"] and r0["prior_mass"] == r1["prior_mass"]
    # ... and those are the cache's files, image by image
    cache = tiny_with_caches / "casa_uncertainty"
    entries = {e["rgb_path"]: e for e in read_manifest(cache)["images"]}
    for key in ("u_sem", "u_photo"):
        assert len(r0["frames"][key]) >= 2
        for name, digest in r0["frames"][key].items():
            array = np.load(cache / entries[name]["outputs"][key]["file"]).astype(np.float32)
            assert hashlib.sha1(np.ascontiguousarray(array).tobytes()).hexdigest() == digest, (key, name)
    # different images have different maps (the per-frame digests are not all one value)
    assert len(set(r0["frames"]["u_sem"].values())) > 1


@pytest.mark.slow
def test_parameters_are_ddp_synchronised_after_every_step(ddp_run):
    proc, records, _ = ddp_run
    assert proc.returncode == 0, _tail(proc)
    r0, r1 = records[0]["steps"], records[1]["steps"]
    # each rank drew its own rays (seed + rank): without the all-reduce the ranks would drift apart
    assert all(a["rays"] is not None for a in r0 + r1)
    assert sum(a["rays"] != b["rays"] for a, b in zip(r0, r1)) >= STEPS - 1
    for a, b in zip(r0, r1):
        assert a["grads"] == b["grads"], f"gradients differ across ranks at step {a['step']}"
        assert a["params"] == b["params"], f"parameters differ across ranks at step {a['step']}"
    assert len({s["params"] for s in r0}) == STEPS  # and the parameters did change at every step


@pytest.mark.slow
def test_every_rank_draws_uncertainty_guided_rays(ddp_run):
    """--pipeline.datamanager.pixel-sampler.guide uncertainty under 2 processes: each rank has the guide maps, draws
    guided rays every step and hands their importance weights to the loss."""
    proc, records, _ = ddp_run
    assert proc.returncode == 0, _tail(proc)
    for rank, rec in records.items():
        for step in rec["steps"]:
            assert step["guided"] and step["guided"]["maps"] and step["guided"]["weights"], (rank, step["step"])
            assert step["guided"]["high_u"] is not None


@pytest.mark.slow
def test_each_rank_loads_the_saua_cache_once(ddp_run):
    proc, records, _ = ddp_run
    assert proc.returncode == 0, _tail(proc)
    assert [records[r]["loads"] for r in range(WORLD_SIZE)] == [1] * WORLD_SIZE
