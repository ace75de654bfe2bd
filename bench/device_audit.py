"""Device audit: what of casa's code would fail or stall on a GPU, found on the CPU.

    .venv/bin/python bench/device_audit.py --data D [--steps 14] [--json OUT.json]

D: a casa dataset with its SAUA caches (``casa synth --preset tiny`` then ``casa precompute --kappa synthetic``).
It trains casa-sdf in this process (``casa train``) for a few steps in each of these settings, then extracts a
mesh, all under a ``torch.overrides.TorchFunctionMode`` that sees every torch call:

* ``lattice``: the defaults (SAUA's annealing at MonoSDF's mass, CALADT with xi on the lattice), guided rays,
  an eval batch and an eval image;
* ``per-sample``: CALADT's exact per-sample xi;
* ``bf16``: the defaults under nerfstudio's mixed precision: its trainer's ``torch.autocast``, which is bfloat16 on
  the CPU (nerfstudio turns mixed precision off on the CPU; the audit turns it back on in the trainer).

It records, with file:line,

* every tensor factory (``zeros``, ``ones``, ``empty``, ``full``, ``arange``, ``linspace``, ``logspace``,
  ``tensor``, ``eye``, ``rand*``, ``as_tensor`` of non-tensor data, ...) called from casa_plugin without a
  ``device=``: on a GPU such a tensor is made on the host. (On this machine the model's device IS the host, so a
  factory that names the wrong device cannot be told from one that names the right one: only a missing device
  is found.) Host-side tensors name ``device="cpu"``, a decision a reader sees;
* every host sync (``.item()``, ``.cpu()``, ``.numpy()``, ``.tolist()``, a tensor's truth value or
  ``float()``/``int()``, formatting, ``nonzero``, ``masked_select``, ``unique``, ``argwhere``, one-argument
  ``where``, and indexing or assigning with a boolean mask: their output's shape depends on the data) per
  training step, attributed to the first casa_plugin or nerfstudio frame on the stack. Steps where nerfstudio
  logs (``steps-per-log``), evaluates or saves, and the first step, are counted apart from the steady state.

The last line reads
``device-less tensor factories in casa_plugin: K; host syncs per step (non-logging): S; bf16 autocast step: finite``
(K summed over every setting and the extraction; S the most casa syncs of any steady-state step; nerfstudio's own
per-step syncs are named above it). Exit status 0 when K = 0, S <= 1 and the bf16 step is finite, 1 otherwise.
"""

from __future__ import annotations

import argparse
import json
import sys
import sysconfig
import tempfile
from collections import Counter
from contextlib import contextmanager
from pathlib import Path
from typing import Dict, List, Optional

import torch
from torch.overrides import TorchFunctionMode

import casa_plugin

ROOT = Path(__file__).resolve().parent.parent
CASA_DIR = str(Path(casa_plugin.__file__).resolve().parent)
TORCH_DIR = str(Path(torch.__file__).resolve().parent)
STDLIB_DIR = str(Path(sysconfig.get_paths()["stdlib"]).resolve())
THIS_FILE = str(Path(__file__).resolve())

#: torch functions that make a tensor from nothing: their device is the default (the host) unless named
FACTORIES = {torch.zeros, torch.ones, torch.empty, torch.full, torch.arange, torch.linspace, torch.logspace,
             torch.tensor, torch.eye, torch.rand, torch.randn, torch.randint, torch.randperm, torch.scalar_tensor,
             torch.empty_strided, torch.tril_indices, torch.triu_indices}
#: Tensor methods and torch functions whose result the host must wait for (a value read, or an output whose
#: shape depends on the data)
SYNC_NAMES = {"item", "__bool__", "__float__", "__int__", "__index__", "__format__", "__repr__", "__str__", "cpu",
              "numpy", "tolist", "nonzero", "masked_select", "unique", "unique_consecutive", "argwhere"}


#: the attribute that marks a tensor as one that lives on the model's device on a GPU (see DeviceAudit)
ON_DEVICE = "_casa_audit_on_device"


def _tensors(values):
    for value in values:
        if isinstance(value, torch.Tensor):
            yield value
        elif isinstance(value, (list, tuple)):
            for item in value:
                if isinstance(item, torch.Tensor):
                    yield item


def on_device(value) -> bool:
    return isinstance(value, torch.Tensor) and getattr(value, ON_DEVICE, False)


def mark_on_device(value) -> None:
    """Mark a tensor (or the tensors of a list, tuple, dict or tensor dataclass) as device-resident."""
    if isinstance(value, torch.Tensor):
        try:
            setattr(value, ON_DEVICE, True)
        except (AttributeError, RuntimeError):  # pragma: no cover - a tensor type without a __dict__
            pass
    elif isinstance(value, dict):
        for item in value.values():
            mark_on_device(item)
    elif isinstance(value, (list, tuple)):
        for item in value:
            mark_on_device(item)
    elif hasattr(value, "__dataclass_fields__"):
        for name in value.__dataclass_fields__:
            mark_on_device(getattr(value, name, None))


def _is_bool_index(index) -> bool:
    items = index if isinstance(index, tuple) else (index,)
    return any(on_device(i) and i.dtype == torch.bool for i in items)


class DeviceAudit(TorchFunctionMode):
    """Records device-less factories and host syncs made from casa_plugin (and nerfstudio's syncs) by phase.

    On this machine every tensor is on the host, so the mode tracks which would be on the GPU: the model's
    parameters and buffers, the cameras of the ray generators and what the datamanager hands the model
    (``next_train`` / ``next_eval``: the ray bundle and the batch) are marked, and every result of a torch call
    with a marked input is marked. A sync counts only on a marked tensor: reading a host tensor (the pixel
    sampler's indices, the optimiser's step counters) does not stall a GPU. A factory's result is not marked (its
    device is unknown here), so a sync on a fresh factory's result alone goes unseen.
    """

    def __init__(self) -> None:
        super().__init__()
        self.trainer = None
        self.setting = "setup"
        self.phases: List[str] = []
        self.factories: Counter = Counter()  # (setting, where, name) -> calls, no device named
        self.syncs: Dict[tuple, Counter] = {}  # (setting, step) -> Counter((owner, where, name))
        self.bf16_results: Counter = Counter()  # setting -> torch calls that returned bfloat16 (autocast at work)

    # --------------------------------------------------------------- bookkeeping
    @contextmanager
    def phase(self, name: str):
        self.phases.append(name)
        try:
            yield
        finally:
            self.phases.pop()

    def _caller(self):
        """(owner, 'file:line') of the innermost frame that is not torch's, the standard library's or this file's:
        owner 'casa' (casa_plugin), 'nerfstudio' or 'other' (another library, e.g. torchmetrics)."""
        frame = sys._getframe(2)
        while frame is not None:
            path = frame.f_code.co_filename
            if path.startswith(CASA_DIR):
                return "casa", f"casa_plugin{path[len(CASA_DIR):]}:{frame.f_lineno}"
            if "/nerfstudio/" in path:
                return "nerfstudio", f"nerfstudio{path.split('/nerfstudio', 1)[1]}:{frame.f_lineno}"
            if path.startswith("<frozen importlib"):
                return "other", "a module's import"
            if not (path.startswith(TORCH_DIR) or path.startswith(STDLIB_DIR) or path == THIS_FILE
                    or path.startswith("<")):
                return "other", f"{path.split('site-packages/')[-1]}:{frame.f_lineno}"
            frame = frame.f_back
        return "other", "?"

    def _step(self):
        if self.phases:
            return self.phases[-1]
        step = getattr(self.trainer, "step", None) if self.trainer is not None else None
        return "setup" if step is None else int(step)

    # --------------------------------------------------------------- the mode
    def __torch_function__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        name = getattr(func, "__name__", str(func))
        if func in FACTORIES or (func is torch.as_tensor and args and not isinstance(args[0], torch.Tensor)):
            owner, where = self._caller()
            if owner == "casa":
                device = kwargs.get("device")
                if device is None:
                    self.factories[(self.setting, where, name)] += 1
        elif self._is_sync(func, name, args, kwargs):
            owner, where = self._caller()
            key = (self.setting, self._step())
            self.syncs.setdefault(key, Counter())[(owner, where, name)] += 1
        result = func(*args, **kwargs)
        if isinstance(result, torch.Tensor) and result.dtype == torch.bfloat16:
            self.bf16_results[self.setting] += 1
        if name not in ("cpu", "numpy", "tolist") and any(on_device(t) for t in _tensors((*args, *kwargs.values()))):
            if not (name == "to" and self._to_host(args, kwargs)):
                mark_on_device(result)
        return result

    @staticmethod
    def _to_host(args, kwargs) -> bool:
        target = kwargs.get("device", args[1] if len(args) > 1 else None)
        return isinstance(target, str) and target.startswith("cpu")

    @classmethod
    def _is_sync(cls, func, name, args, kwargs) -> bool:
        if name in SYNC_NAMES:
            return bool(args) and on_device(args[0])
        if name in ("__getitem__", "__setitem__") and len(args) > 1:
            return _is_bool_index(args[1])
        if name == "where":
            return len(args) + len(kwargs) == 1 and on_device(args[0])
        if name == "to":
            return bool(args) and on_device(args[0]) and cls._to_host(args, kwargs)
        return False


# ------------------------------------------------------------------- the runs
def _train_flags(steps: int) -> List[str]:
    """A small field, few rays; steps-per-log 5, an eval batch and image at step 5, a checkpoint at the end."""
    return ["--max-num-iterations", str(steps), "--optimizers.fields.scheduler.max-steps", str(steps),
            "--optimizers.fields.scheduler.warm-up-end", "2", "--steps-per-save", "1000000",
            "--logging.steps-per-log", "5", "--steps-per-eval-batch", "5", "--steps-per-eval-image", "5",
            "--steps-per-eval-all-images", "1000000", "--pipeline.datamanager.train-num-rays-per-batch", "64",
            "--pipeline.datamanager.eval-num-rays-per-batch", "64", "--pipeline.model.eval-num-rays-per-chunk",
            "4096", "--pipeline.model.num-samples", "8", "--pipeline.model.num-samples-importance", "8",
            "--pipeline.model.sdf-field.hidden-dim", "32", "--pipeline.model.sdf-field.hidden-dim-color", "32",
            "--pipeline.model.sdf-field.num-levels", "4", "--pipeline.model.sdf-field.log2-hashmap-size", "12",
            "--pipeline.model.caladt.tau-0", "0.0", "--pipeline.model.caladt.tau-1", "0.2",  # CALADT on early
            "--pipeline.model.saua.histogram-every", "5",  # SAUA's histogram at nerfstudio's logging steps
            "--machine.seed", "0"]


PER_SAMPLE, BF16 = "per-sample", "bf16"
#: where the per-sample xi selects its near-surface samples (the one compaction it needs)
COMPACTION = "casa_plugin/core/caladt.py"
SETTINGS = {
    "lattice": ["--pipeline.datamanager.pixel-sampler.guide", "uncertainty"],
    PER_SAMPLE: ["--pipeline.model.caladt.xi-points", "per-sample"],
    "bf16": [],  # mixed precision, forced on in the trainer (see run_audit): torch.autocast("cpu") is bfloat16
}


def _logging_steps(trainer_config, steps: int) -> set:
    from nerfstudio.utils.misc import step_check

    c = trainer_config
    # steps 0 and 1 are warm-up: nerfstudio's first step, and the gate's first open step (tau-0 0 here), where the
    # xi lattice's first lookup fills it at once (one host read, once per run)
    return {s for s in range(steps) if s <= 1 or s == steps - 1
            or step_check(s, c.logging.steps_per_log, run_at_zero=True)
            or any(step_check(s, n) for n in (c.steps_per_eval_batch, c.steps_per_eval_image,
                                              c.steps_per_eval_all_images, c.steps_per_save))}


def run_audit(data: Path, work: Path, steps: int = 14) -> dict:
    """Train every setting of :data:`SETTINGS` and extract a mesh under :class:`DeviceAudit`; the findings."""
    from casa_plugin.cli import main
    from casa_plugin.ns.caladt import CaladtSDFField
    from casa_plugin.ns.pipeline import CasaPipeline
    from casa_plugin.ns.trainer import CasaTrainer

    audit = DeviceAudit()
    originals = {name: getattr(CasaTrainer, name) for name in ("setup", "eval_iteration", "save_checkpoint")}
    original_loss = CasaPipeline.get_train_loss_dict
    losses: Dict[str, list] = {}
    dtypes: Dict[str, dict] = {}

    def setup(self, *args, **kwargs):
        audit.trainer = self
        result = originals["setup"](self, *args, **kwargs)
        if audit.setting == BF16:
            # nerfstudio turns mixed precision off on the CPU; on a GPU it is this same autocast (float16 there)
            self.mixed_precision = True
        model, datamanager = self.pipeline.model, self.pipeline.datamanager
        for tensor in (*model.parameters(), *model.buffers()):
            mark_on_device(tensor)
        for generator in ("train_ray_generator", "eval_ray_generator"):
            cameras = getattr(getattr(datamanager, generator, None), "cameras", None)
            if cameras is not None:
                mark_on_device(cameras)
        mark_on_device(getattr(datamanager, "_maps", None))  # the SAUA maps, on the model's device
        for name in ("next_train", "next_eval"):
            method = getattr(datamanager, name)

            def handed_to_the_model(step, _method=method):
                out = _method(step)
                mark_on_device(out)
                return out
            setattr(datamanager, name, handed_to_the_model)
        return result

    def wrapped(phase):
        def method(self, *args, **kwargs):
            with audit.phase(phase):
                return originals[phase](self, *args, **kwargs)
        return method

    def get_train_loss_dict(self, step):
        out = original_loss(self, step)
        # kept as tensors and read after the run: a read here would be a sync of the audit's own
        losses.setdefault(audit.setting, []).append({k: v.detach().clone() for k, v in out[1].items()})
        model = self.model
        weights = getattr(model, "last_prior_weights", None)
        dtypes[audit.setting] = {"prior_weights": str(weights.dtype) if weights is not None else None,
                                 "xi": xi_dtypes.get(audit.setting), "psi": psi_dtypes.get(audit.setting),
                                 "rgb": str(out[0]["rgb"].dtype), "loss": str(out[1]["rgb_loss"].dtype)}
        return out

    original_modulation = CaladtSDFField.modulation
    xi_dtypes: Dict[str, str] = {}
    psi_dtypes: Dict[str, str] = {}

    def modulation(self, *args, **kwargs):
        psi = original_modulation(self, *args, **kwargs)
        xi_dtypes[audit.setting], psi_dtypes[audit.setting] = str(self._per_sample_xi.dtype), str(psi.dtype)
        return psi

    CaladtSDFField.modulation = modulation
    CasaTrainer.setup = setup
    CasaTrainer.eval_iteration = wrapped("eval_iteration")
    CasaTrainer.save_checkpoint = wrapped("save_checkpoint")
    CasaPipeline.get_train_loss_dict = get_train_loss_dict
    results = {"settings": {}}
    try:
        with audit:
            for setting, flags in SETTINGS.items():
                audit.setting, audit.trainer = setting, None
                out = work / setting
                argv = ["train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir",
                        str(out), "--timestamp", "run", "--overwrite", "--", *_train_flags(steps), *flags]
                code = main(argv)
                trainer = audit.trainer
                results["settings"][setting] = {
                    "exit": code, "logging_steps": sorted(_logging_steps(trainer.config, steps)) if trainer else [],
                    "losses_finite": bool(losses.get(setting)) and all(
                        bool(torch.isfinite(v).all()) for step in losses[setting] for v in step.values()),
                    "dtypes": dtypes.get(setting, {})}
            audit.setting, audit.trainer = "extraction", None
            config = work / "lattice" / data.name / "casa-sdf" / "run" / "config.yml"
            with audit.phase("extraction"):
                code = main(["extract-mesh", "--load-config", str(config), "--resolution", "32", "--output",
                             str(work / "mesh.ply")])
            results["extraction_exit"] = code
    finally:
        for name, method in originals.items():
            setattr(CasaTrainer, name, method)
        CasaPipeline.get_train_loss_dict = original_loss
        CaladtSDFField.modulation = original_modulation
    return _findings(audit, results, steps)


def _findings(audit: DeviceAudit, results: dict, steps: int) -> dict:
    factories = [{"setting": s, "where": w, "call": n, "count": c} for (s, w, n), c in sorted(audit.factories.items())]
    per_step, nerfstudio_steady, casa_steady, logging_syncs = {}, Counter(), Counter(), Counter()
    for (setting, step), calls in audit.syncs.items():
        if not isinstance(step, int) or setting == "extraction":
            continue
        logging = step in set(results["settings"].get(setting, {}).get("logging_steps", []))
        casa = sum(c for (owner, _, _), c in calls.items() if owner == "casa")
        if logging:
            for (owner, where, name), c in calls.items():
                if owner == "casa":
                    logging_syncs[(where, name)] += c
            continue
        per_step.setdefault(setting, {})[step] = casa
        for (owner, where, name), c in calls.items():
            (casa_steady if owner == "casa" else nerfstudio_steady)[(owner, where, name)] += c
    steady_steps = sum(len(v) for v in per_step.values())
    s = max((n for name, v in per_step.items() if name != PER_SAMPLE for n in v.values()), default=0)
    s_per_sample = max(per_step.get(PER_SAMPLE, {}).values(), default=0)
    bf16 = results["settings"].get(BF16, {})
    return {
        "K": sum(f["count"] for f in factories), "S": s, "S_per_sample": s_per_sample, "steps": steps,
        "per_sample_extra": sorted({w for (st, step), calls in audit.syncs.items()
                                    if st == PER_SAMPLE and step in per_step.get(PER_SAMPLE, {})
                                    for (o, w, _n) in calls if o == "casa" and "step_end" not in w}),
        "bf16_finite": bool(bf16.get("exit") == 0 and bf16.get("losses_finite")),
        "bf16_results": dict(audit.bf16_results),
        "factories": factories,
        "casa_syncs_per_steady_step": per_step,
        "casa_steady_syncs": [{"where": w, "call": n, "per_step": c / max(1, steady_steps)}
                              for (_, w, n), c in sorted(casa_steady.items())],
        "other_steady_syncs": [{"owner": o, "where": w, "call": n, "per_step": c / max(1, steady_steps)}
                               for (o, w, n), c in sorted(nerfstudio_steady.items())],
        "casa_logging_step_syncs": [{"where": w, "call": n, "count": c} for (w, n), c in sorted(logging_syncs.items())],
        "runs": results,
    }


def summary_line(findings: dict) -> str:
    bf16 = "finite" if findings["bf16_finite"] else "NOT finite (or failed)"
    return (f"device-less tensor factories in casa_plugin: {findings['K']}; host syncs per step (non-logging): "
            f"{findings['S']}; bf16 autocast step: {bf16}")


def ok(findings: dict) -> bool:
    """K = 0; S <= 1 (the step-end read); per-sample xi adds at most its one near-surface compaction."""
    extra = findings["per_sample_extra"]
    return (findings["K"] == 0 and findings["S"] <= 1 and findings["bf16_finite"]
            and findings["S_per_sample"] <= 2 and all(w.startswith(COMPACTION) for w in extra))


def report(findings: dict) -> str:
    lines = []
    for f in findings["factories"]:
        lines.append(f"device-less factory  {f['call']:<10} {f['where']}  ({f['setting']}, {f['count']} calls)")
    for f in findings["casa_steady_syncs"]:
        lines.append(f"casa sync per step   {f['call']:<10} {f['where']}  ({f['per_step']:.2f} per steady step)")
    for f in findings["other_steady_syncs"]:
        lines.append(f"{f['owner']} sync per step {f['call']:<10} {f['where']}  ({f['per_step']:.2f} per steady step)")
    n_log = sum(f["count"] for f in findings["casa_logging_step_syncs"])
    lines.append(f"casa syncs at logging, evaluation and first/last steps (not counted in S): {n_log}")
    for setting, run in findings["runs"]["settings"].items():
        lines.append(f"setting {setting}: exit {run['exit']}, losses finite {run['losses_finite']}, dtypes "
                     f"{run['dtypes']}, {findings['bf16_results'].get(setting, 0)} bfloat16 results")
    lines.append(f"extraction: exit {findings['runs'].get('extraction_exit')}")
    lines.append(f"xi-points per-sample: {findings['S_per_sample']} host syncs per step: the step-end read and the "
                 f"near-surface compaction of the paper's per-sample xi ({', '.join(findings['per_sample_extra'])}), "
                 "which evaluates |H_est| (2 normal queries) only where |f| < band")
    lines.append(summary_line(findings))
    return "\n".join(lines)


def main(argv: Optional[List[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--data", type=Path, required=True, help="a casa dataset with its SAUA caches")
    parser.add_argument("--steps", type=int, default=14, help="training steps per setting (default 14)")
    parser.add_argument("--work", type=Path, default=None, help="folder for the runs (default: a temporary one)")
    parser.add_argument("--json", type=Path, default=None, help="write the findings here")
    args = parser.parse_args(argv)
    if args.steps < 8:
        parser.error("--steps must be >= 8 (steps 0, 5, 10 and the last are logging steps)")
    with tempfile.TemporaryDirectory(prefix="device-audit-") as tmp:
        findings = run_audit(args.data.resolve(), (args.work or Path(tmp)).resolve(), args.steps)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(findings, indent=1))
    print(report(findings), flush=True)
    return 0 if ok(findings) else 1


if __name__ == "__main__":
    sys.exit(main())
