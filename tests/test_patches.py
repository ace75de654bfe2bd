"""The upstreamable nerfstudio patches in ``patches/`` apply to the installed nerfstudio and work.

* every ``patches/*.patch`` has an explanatory header and touches only ``nerfstudio/...`` files;
* a dry run applies it cleanly (no fuzz, no offset) against the INSTALLED nerfstudio source, with
  ``patch`` and/or ``git apply`` (whichever exist; a negative control makes sure the check can fail);
* applied to a copy of the affected files, the result still compiles, and all patches stack;
* the patched modules (loaded from the copy, the installed package is never modified) behave as the
  headers claim: SDFField builds without tinycudann, marching cubes runs on CPU with small
  resolutions, SurfaceModel builds offline without LPIPS, the mono depth loss takes any batch, and
  the multi-process launch and the pipeline's DDP wrap work on CPU (gloo).
"""

from __future__ import annotations

import importlib.util
import os
import py_compile
import re
import shutil
import socket
import subprocess
import sys
import types
from pathlib import Path
from typing import Dict, List

import pytest

REPO = Path(__file__).resolve().parents[1]
PATCH_DIR = REPO / "patches"
PATCHES = sorted(PATCH_DIR.glob("*.patch"))
EXPECTED = [
    "0001-sdf-field-torch-encoding-fallback.patch",
    "0002-marching-cubes-device.patch",
    "0003-surface-model-offline-lpips.patch",
    "0004-mono-depth-loss-any-batch.patch",
    "0006-distributed-cpu-gloo.patch",
]


def _site_dir() -> Path:
    """The directory that holds the installed ``nerfstudio`` package (site-packages)."""
    spec = importlib.util.find_spec("nerfstudio")
    assert spec is not None and spec.origin, "nerfstudio is not installed"
    return Path(spec.origin).resolve().parent.parent


SITE = _site_dir()


# ----------------------------------------------------------------------------------------------
# helpers
# ----------------------------------------------------------------------------------------------
def _header(text: str) -> str:
    """Lines before the first ``---`` / ``diff`` line (ignored by patch and git apply)."""
    out: List[str] = []
    for line in text.splitlines():
        if line.startswith("--- ") or line.startswith("diff "):
            break
        out.append(line)
    return "\n".join(out)


def _touched(text: str) -> List[str]:
    """Paths (without the a/ b/ prefix) that the patch modifies."""
    olds = [m.group(1) for m in re.finditer(r"^--- (\S+)", text, re.M)]
    news = [m.group(1) for m in re.finditer(r"^\+\+\+ (\S+)", text, re.M)]
    assert olds and len(olds) == len(news), "malformed unified diff"
    paths = []
    for old, new in zip(olds, news):
        assert old.startswith("a/") and new.startswith("b/"), (old, new)
        assert old[2:] == new[2:], f"renames are not expected: {old} -> {new}"
        paths.append(new[2:])
    return paths


def _git_env(cwd: Path) -> Dict[str, str]:
    # Never let `git apply` discover an enclosing repository (the venv may live inside one, in which
    # case git would re-root or ignore the paths): treat cwd as a plain directory, like `patch`.
    env = dict(os.environ)
    env["GIT_CEILING_DIRECTORIES"] = str(cwd.resolve().parent)
    return env


def _tools() -> List[str]:
    return [t for t in ("patch", "git") if shutil.which(t)]


def _check(tool: str, patch_file: Path, target: Path, reverse: bool = False) -> subprocess.CompletedProcess:
    """Dry-run ``patch_file`` against ``target`` (a directory that holds ``nerfstudio/``)."""
    if tool == "patch":
        # --forward: with --batch alone, patch silently "assumes -R" for an already applied patch and succeeds
        cmd = ["patch", "--dry-run", "--batch", "--forward", "--fuzz=0", "-p1", "-d", str(target)]
        cmd += ["-i", str(patch_file)]
        if reverse:
            cmd.insert(1, "-R")
        return subprocess.run(cmd, capture_output=True, text=True)
    cmd = ["git", "apply", "--check", "-v", "-p1", str(patch_file)]
    if reverse:
        cmd.insert(2, "-R")
    return subprocess.run(cmd, capture_output=True, text=True, cwd=target, env=_git_env(target))


def _clean(tool: str, proc: subprocess.CompletedProcess) -> bool:
    out = proc.stdout + proc.stderr
    lowered = out.lower()
    return proc.returncode == 0 and not any(w in lowered for w in ("fuzz", "offset", "reversed", "previously applied"))


def _apply(patch_file: Path, target: Path) -> None:
    """Really apply ``patch_file`` inside ``target`` (a scratch copy)."""
    tools = _tools()
    if not tools:
        pytest.skip("neither `patch` nor `git` is installed: cannot apply patches")
    if tools[0] == "patch":
        cmd = ["patch", "--batch", "--forward", "--fuzz=0", "-p1", "-d", str(target), "-i", str(patch_file)]
        proc = subprocess.run(cmd, capture_output=True, text=True)
    else:
        cmd = ["git", "apply", "-p1", str(patch_file)]
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=target, env=_git_env(target))
    assert proc.returncode == 0, f"{' '.join(cmd)} failed:\n{proc.stdout}\n{proc.stderr}"


def _copy_affected(patches: List[Path], dest: Path) -> List[Path]:
    files = []
    for p in patches:
        for rel in _touched(p.read_text()):
            src, dst = SITE / rel, dest / rel
            if not dst.exists():
                dst.parent.mkdir(parents=True, exist_ok=True)
                shutil.copy2(src, dst)
                files.append(dst)
    return files


def _patched_tree(tmp_path: Path, names: List[str]) -> Path:
    root = tmp_path / "patched"
    patches = [PATCH_DIR / n for n in names]
    _copy_affected(patches, root)
    for p in patches:
        _apply(p, root)
    return root


def _load(path: Path, name: str, monkeypatch) -> types.ModuleType:
    """Import a (patched) module file under a private name; its own imports use the installed package."""
    spec = importlib.util.spec_from_file_location(name, path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    monkeypatch.setitem(sys.modules, name, mod)
    spec.loader.exec_module(mod)
    return mod


def _patch_id(p: Path) -> str:
    return p.name


# ----------------------------------------------------------------------------------------------
# static checks
# ----------------------------------------------------------------------------------------------
def test_expected_patches_exist():
    names = [p.name for p in PATCHES]
    for n in EXPECTED:
        assert n in names, f"missing patches/{n}"


@pytest.mark.parametrize("patch_file", PATCHES, ids=_patch_id)
def test_patch_has_explanatory_header(patch_file: Path):
    header = _header(patch_file.read_text())
    lines = [line for line in header.splitlines() if line.strip()]
    assert len(lines) >= 5 and len(header) >= 300, f"{patch_file.name}: header too short:\n{header}"
    for word in ("bug", "symptom", "fix"):
        assert re.search(rf"\b{word}", header, re.I), f"{patch_file.name}: header does not explain the {word}"
    # the header must not contain lines that patch/git would take for diff syntax
    for line in header.splitlines():
        assert not line.startswith(("+++", "@@", "Index:", "*** ", "diff ")), line


@pytest.mark.parametrize("patch_file", PATCHES, ids=_patch_id)
def test_patch_touches_only_nerfstudio(patch_file: Path):
    paths = _touched(patch_file.read_text())
    for rel in paths:
        assert rel.startswith("nerfstudio/"), rel
        assert ".." not in Path(rel).parts and not Path(rel).is_absolute(), rel
        assert rel.endswith(".py"), rel
        assert (SITE / rel).is_file(), f"{rel} does not exist in the installed nerfstudio ({SITE})"


# ----------------------------------------------------------------------------------------------
# applies to the installed nerfstudio
# ----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("patch_file", PATCHES, ids=_patch_id)
def test_patch_applies_cleanly_to_installed_nerfstudio(patch_file: Path):
    tools = _tools()
    if not tools:
        pytest.skip("neither `patch` nor `git` is installed: cannot dry-run the patches")
    for tool in tools:
        proc = _check(tool, patch_file, SITE)
        if _clean(tool, proc):
            continue
        # already applied (possibly together with the others, hence offsets are fine here)?
        if _check(tool, patch_file, SITE, reverse=True).returncode == 0:
            pytest.skip(f"{patch_file.name} is already applied to the installed nerfstudio at {SITE}")
        pytest.fail(
            f"{patch_file.name} does not apply cleanly ({tool}) to {SITE}:\n{proc.stdout}\n{proc.stderr}"
        )


def test_dry_run_check_can_fail(tmp_path: Path):
    """Negative control: a patch whose context does not match is rejected by every tool used above."""
    tools = _tools()
    if not tools:
        pytest.skip("neither `patch` nor `git` is installed")
    text = (PATCH_DIR / EXPECTED[3]).read_text()
    bad = text.replace(" depth_pred = outputs[\"depth\"]", " depth_pred = outputs[\"not-the-depth\"]", 1)
    assert bad != text
    bad_file = tmp_path / "bad.patch"
    bad_file.write_text(bad)
    for tool in tools:
        assert not _clean(tool, _check(tool, bad_file, SITE)), f"{tool} accepted a non-matching patch"
    # an already applied patch is not "applying cleanly" either (patch --batch alone would say it does)
    good = PATCH_DIR / EXPECTED[0]
    root = _patched_tree(tmp_path, [good.name])
    for tool in tools:
        assert not _clean(tool, _check(tool, good, root)), f"{tool} accepted an already applied patch"
        assert _check(tool, good, root, reverse=True).returncode == 0


@pytest.mark.parametrize("patch_file", PATCHES, ids=_patch_id)
def test_patched_copy_compiles(patch_file: Path, tmp_path: Path):
    root = tmp_path / "copy"
    files = _copy_affected([patch_file], root)
    before = {f: f.read_text() for f in files}
    _apply(patch_file, root)
    for f in files:
        assert f.read_text() != before[f], f"{f} unchanged by {patch_file.name}"
        py_compile.compile(str(f), cfile=str(tmp_path / "out.pyc"), doraise=True)


def test_all_patches_stack_and_compile(tmp_path: Path):
    root = _patched_tree(tmp_path, [p.name for p in PATCHES])
    for rel in sorted({r for p in PATCHES for r in _touched(p.read_text())}):
        py_compile.compile(str(root / rel), cfile=str(tmp_path / "out.pyc"), doraise=True)


# ----------------------------------------------------------------------------------------------
# the patched modules do what the headers say (loaded from the scratch copy)
# ----------------------------------------------------------------------------------------------
def _small_sdf_config(sdf_mod, **kw):
    defaults = dict(
        num_layers=2,
        hidden_dim=32,
        geo_feat_dim=15,
        num_layers_color=2,
        hidden_dim_color=32,
        appearance_embedding_dim=8,
        num_levels=4,
        max_res=64,
        base_res=8,
        log2_hashmap_size=12,
    )
    defaults.update(kw)
    return sdf_mod.SDFFieldConfig(**defaults)


@pytest.mark.skipif(EXPECTED[0] not in [p.name for p in PATCHES], reason="patch 0001 missing")
def test_patched_sdf_field_builds_without_tcnn(tmp_path: Path, monkeypatch):
    import torch

    from nerfstudio.field_components.spatial_distortions import SceneContraction

    root = _patched_tree(tmp_path, [EXPECTED[0]])
    sdf_mod = _load(root / "nerfstudio/fields/sdf_field.py", "_casa_patched_sdf_field", monkeypatch)
    # force the no-tinycudann code path even on a machine that has it
    monkeypatch.setattr(sdf_mod, "TCNN_EXISTS", False)
    aabb = torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]])
    pts = torch.rand(64, 3) * 2 - 1

    # default: no grid features -> no grid at all, zeros of the same width feed the MLP
    field = sdf_mod.SDFField(_small_sdf_config(sdf_mod), aabb, num_images=2)
    assert field.encoding is None
    assert field.grid_feature_dim == 4 * 2
    assert field.glin0.in_features == 3 + field.position_encoding.get_out_dim() + 8
    out = field.forward_geonetwork(pts)
    assert out.shape == (64, 1 + 15) and torch.isfinite(out).all()

    # grid features -> nerfstudio's torch HashEncoding, trainable
    cfg = _small_sdf_config(sdf_mod, use_grid_feature=True)
    field = sdf_mod.SDFField(cfg, aabb, num_images=2, spatial_distortion=SceneContraction(order=float("inf")))
    from nerfstudio.field_components.encodings import HashEncoding

    assert isinstance(field.encoding, HashEncoding) and field.encoding.get_out_dim() == field.grid_feature_dim
    out = field.forward_geonetwork(pts)
    assert out.shape == (64, 16) and torch.isfinite(out).all()
    out.sum().backward()
    assert field.encoding.hash_table.grad is not None


@pytest.mark.skipif(EXPECTED[1] not in [p.name for p in PATCHES], reason="patch 0002 missing")
def test_patched_marching_cubes_runs_on_cpu_small_resolution(tmp_path: Path, monkeypatch):
    import numpy as np
    import torch

    root = _patched_tree(tmp_path, [EXPECTED[1]])
    mc = _load(root / "nerfstudio/exporter/marching_cubes.py", "_casa_patched_marching_cubes", monkeypatch)
    seen = set()

    def sphere(x: torch.Tensor) -> torch.Tensor:
        seen.add(x.device.type)
        return x.norm(dim=-1) - 0.5

    mesh = mc.generate_mesh_with_multires_marching_cubes(sphere, resolution=64, device="cpu")
    assert seen == {"cpu"}
    radii = np.linalg.norm(np.asarray(mesh.vertices), axis=1)
    assert len(radii) > 100 and abs(radii.mean() - 0.5) < 0.02
    for bad in (100, 768):
        with pytest.raises(AssertionError, match="resolution"):
            mc.generate_mesh_with_multires_marching_cubes(sphere, resolution=bad, device="cpu")
    exporter_src = (root / "nerfstudio/scripts/exporter.py").read_text()
    assert "device=pipeline.model.device" in exporter_src
    assert ".cuda()" not in (root / "nerfstudio/exporter/marching_cubes.py").read_text()


@pytest.fixture
def patched_surface_model(tmp_path: Path, monkeypatch):
    """Patched SurfaceModel module (needs patched SDFField too, when tinycudann is missing)."""
    root = _patched_tree(tmp_path, EXPECTED)
    sdf_mod = _load(root / "nerfstudio/fields/sdf_field.py", "nerfstudio.fields.sdf_field", monkeypatch)
    monkeypatch.setattr(sdf_mod, "TCNN_EXISTS", False)
    mod = _load(root / "nerfstudio/models/base_surface_model.py", "_casa_patched_base_surface_model", monkeypatch)
    return mod, sdf_mod


def _offline(monkeypatch, tmp_path: Path) -> None:
    def refuse(*args, **kwargs):
        raise OSError("network access is disabled in this test")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr("urllib.request.urlopen", refuse)
    monkeypatch.setenv("TORCH_HOME", str(tmp_path / "empty-torch-home"))  # no cached AlexNet


def _tiny_surface_model(mod, sdf_mod, **cfg_kw):
    import torch

    from nerfstudio.data.scene_box import SceneBox

    class _Tiny(mod.SurfaceModel):
        def sample_and_forward_field(self, ray_bundle):  # pragma: no cover - not used here
            raise NotImplementedError

    cfg = mod.SurfaceModelConfig(sdf_field=_small_sdf_config(sdf_mod), background_model="none", **cfg_kw)
    box = SceneBox(aabb=torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    return _Tiny(config=cfg, scene_box=box, num_train_data=2)


@pytest.mark.skipif(EXPECTED[2] not in [p.name for p in PATCHES], reason="patch 0003 missing")
def test_patched_surface_model_builds_offline_without_lpips(patched_surface_model, monkeypatch, tmp_path):
    import torch

    mod, sdf_mod = patched_surface_model
    _offline(monkeypatch, tmp_path)
    model = _tiny_surface_model(mod, sdf_mod)
    assert model.lpips is None
    h = w = 16
    outputs = {
        "rgb": torch.rand(h, w, 3),
        "accumulation": torch.rand(h, w, 1),
        "normal": torch.rand(h, w, 3) * 2 - 1,
        "depth": torch.rand(h, w, 1),
    }
    metrics, images = model.get_image_metrics_and_images(outputs, {"image": torch.rand(h, w, 3)})
    assert "lpips" not in metrics  # omitted, never NaN
    assert set(metrics) == {"psnr", "ssim"} and all(v == v for v in metrics.values())
    assert "img" in images


@pytest.mark.skipif(EXPECTED[3] not in [p.name for p in PATCHES], reason="patch 0004 missing")
def test_patched_mono_depth_loss_any_batch_size(patched_surface_model, monkeypatch, tmp_path):
    import torch

    mod, sdf_mod = patched_surface_model
    _offline(monkeypatch, tmp_path)
    model = _tiny_surface_model(mod, sdf_mod, mono_depth_loss_mult=0.1)
    model.train()
    for n in (1000, 37, 64):  # not (all) multiples of 32
        outputs = {
            "rgb": torch.rand(n, 3),
            "accumulation": torch.rand(n, 1),
            "eik_grad": torch.randn(n * 4, 3),
            "depth": torch.rand(n, 1) * 3,
        }
        batch = {"image": torch.rand(n, 3), "depth": torch.rand(n)}
        losses = model.get_loss_dict(outputs, batch)
        assert "depth_loss" in losses and torch.isfinite(losses["depth_loss"]), n


@pytest.mark.skipif(EXPECTED[4] not in [p.name for p in PATCHES], reason="patch 0006 missing")
def test_patched_distributed_worker_and_ddp_wrap_run_on_cpu_gloo(tmp_path: Path, monkeypatch):
    """The patched launcher starts a gloo process group without CUDA, and inside it the patched
    VanillaPipeline wraps a CPU model in DDP (here one process that a 2-process pipeline runs in);
    the installed ones refuse both (negative controls)."""
    import torch
    import torch.distributed as dist
    from torch import nn
    from torch.nn.parallel import DistributedDataParallel as DDP

    from nerfstudio.pipelines import base_pipeline as host_pipeline
    from nerfstudio.scripts import train as host_train
    from nerfstudio.utils import comms

    root = _patched_tree(tmp_path, [EXPECTED[4]])
    train_mod = _load(root / "nerfstudio/scripts/train.py", "_casa_patched_train", monkeypatch)
    pipe_mod = _load(root / "nerfstudio/pipelines/base_pipeline.py", "_casa_patched_base_pipeline", monkeypatch)
    monkeypatch.setattr(comms, "LOCAL_PROCESS_GROUP", None)

    class _Dataset(list):
        scene_box = None
        metadata: dict = {}

    class _DataManager(nn.Module):
        train_dataset = _Dataset([0, 1])

    class _Part:  # stands for config.datamanager / config.model: setup(**kwargs) builds the part
        def __init__(self, build):
            self.build = build

        def setup(self, **kwargs):
            return self.build()

    config = types.SimpleNamespace(datamanager=_Part(_DataManager), model=_Part(lambda: nn.Linear(3, 1)))
    seen = {}

    def main_func(local_rank, world_size, cfg, global_rank):
        assert dist.is_initialized() and dist.get_backend() == "gloo"
        with pytest.raises(ValueError, match="device_ids"):
            host_pipeline.VanillaPipeline(config, device="cpu", world_size=2, local_rank=1)
        pipe = pipe_mod.VanillaPipeline(config, device="cpu", world_size=2, local_rank=1)
        assert isinstance(pipe._model, DDP) and isinstance(pipe.model, nn.Linear)
        pipe._model(torch.ones(4, 3)).sum().backward()
        seen["grad"] = pipe.model.weight.grad.clone()

    if not torch.cuda.is_available():
        with pytest.raises(AssertionError, match="cuda"):
            host_train._distributed_worker(0, main_func, 1, 1, 0, f"file://{tmp_path / 'host-pg'}", None,
                                           device_type="cpu")
        assert not dist.is_initialized()
    try:
        train_mod._distributed_worker(0, main_func, 1, 1, 0, f"file://{tmp_path / 'pg'}", None, device_type="cpu")
    finally:
        if dist.is_initialized():
            dist.destroy_process_group()
    assert torch.equal(seen["grad"], torch.full((1, 3), 4.0))  # d/dW sum(W x + b) over 4 rows of ones
