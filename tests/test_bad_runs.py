"""Broken caches and runs are refused with ONE clear line, and never look like success: a SAUA cache that no
longer matches its cameras, unreadable or diverged checkpoints, a field with no surface, a non-finite loss.
Exit status 2 = refused input, 3 = training stopped on a non-finite value, 4 = no surface.
"""

from __future__ import annotations

import json
import shlex
import shutil
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, List, Optional

import numpy as np
import pytest

from casa_plugin import exit_codes
from bad_input_helpers import assert_one_clear_line, edit_meta, nan_entry, pairs, pairs_file, run_casa, set_c2w, train_argv

# ----------------------------------------------------------------------------- 3. SAUA cache vs cameras
@pytest.fixture(scope="module")
def cached_scene(tiny_dataset, tmp_path_factory) -> Path:
    from casa_plugin.saua.precomputation import PrecomputeOptions, precompute

    root = tmp_path_factory.mktemp("saua") / "my scene"  # a space: the suggested command must quote it
    shutil.copytree(tiny_dataset, root)
    precompute(root, PrecomputeOptions(device="cpu"), log=lambda msg: None)
    return root


def _move_pose(meta):
    meta["frames"][3]["camtoworld"][0][3] += 0.05


def _move_focal(meta):
    meta["frames"][8]["intrinsics"][0][0] *= 1.1


def _old_manifest(data: Path) -> None:
    path = data / "casa_uncertainty" / "manifest.json"
    manifest = json.loads(path.read_text())
    for entry in manifest["images"]:
        entry.pop("cameras")
    path.write_text(json.dumps(manifest))


def _half_resolution(data: Path) -> None:
    """The whole dataset at half the size (images, priors, intrinsics, height/width), consistently."""
    import cv2

    meta = json.loads((data / "meta_data.json").read_text())
    for frame in meta["frames"]:
        rgb = data / frame["rgb_path"]
        cv2.imwrite(str(rgb), cv2.resize(cv2.imread(str(rgb)), (32, 24), interpolation=cv2.INTER_AREA))
        for key in ("mono_depth_path", "mono_normal_path", "sensor_depth_path", "kappa_path"):
            path = data / frame[key]
            np.save(path, np.ascontiguousarray(np.load(path)[..., ::2, ::2]))
        k = np.asarray(frame["intrinsics"], dtype=np.float64)
        k[:2, :3] *= 0.5
        frame["intrinsics"] = k.tolist()
    meta.update(height=24, width=32)
    (data / "meta_data.json").write_text(json.dumps(meta))


CACHE_CASES = [
    ("pose-edited", lambda d: edit_meta(d, _move_pose), ["stale", "frame 3", "casa precompute --data"]),
    ("intrinsics-edited", lambda d: edit_meta(d, _move_focal), ["stale", "frame 8", "casa precompute --data"]),
    ("pairs-entry-edited", pairs_file("0 1 2\n1 3\n2 0\n3 1\n4 6\n5 8\n6 4\n7 5\n8 5\n9 4\n"),
     ["stale", "source views", "casa precompute --data"]),
    ("pairs-removed", pairs(None), ["stale", "'pairs'", "casa precompute --data"]),
    ("image-size-changed", _half_resolution, ["cached maps are 64x48", "images are 32x24", "--force"]),
    ("old-cache-without-cameras", _old_manifest, ["older casa precompute", "--force"]),
    ("manifest-deleted", lambda d: (d / "casa_uncertainty" / "manifest.json").unlink(),
     ["no SAUA uncertainty cache", "create it with: casa precompute --data"]),
]


@pytest.mark.parametrize("case", CACHE_CASES, ids=[c[0] for c in CACHE_CASES])
def test_stale_cache_is_refused_at_datamanager_setup(case, cached_scene, tmp_path):
    from casa_plugin.ns.data import CasaDataParserConfig
    from casa_plugin.ns.uncertainty_datamanager import CasaUncertaintyDataManagerConfig
    from casa_plugin.saua.cache import UncertaintyCacheError

    data = tmp_path / "my scene"
    shutil.copytree(cached_scene, data)
    case[1](data)
    cfg = CasaUncertaintyDataManagerConfig(dataparser=CasaDataParserConfig(data=data), uncertainty="on",
                                           train_num_rays_per_batch=64)
    with pytest.raises(UncertaintyCacheError) as info:
        cfg.setup(device="cpu", test_mode="val")
    message = str(info.value)
    for word in case[2]:
        assert word in message, (word, message)
    assert f"--data {shlex.quote(str(data.absolute()))}" in message  # pasteable: the space is quoted


def test_unchanged_cache_still_loads(cached_scene):
    from casa_plugin.saua.cache import dataset_cache

    cache, rgbs = dataset_cache(cached_scene)
    assert cache.u_sem.shape == (10, 48, 64) and len(rgbs) == 10


@pytest.mark.slow
def test_deleted_manifest_fails_casa_sdf_at_setup(cached_scene, tmp_path, capsys):
    data = tmp_path / "my scene"
    shutil.copytree(cached_scene, data)
    (data / "casa_uncertainty" / "manifest.json").unlink()
    code, out, err = run_casa(train_argv(data, tmp_path / "out", "--max-num-iterations", "2", method="casa-sdf"),
                              capsys)
    assert_one_clear_line(code, err, 2, ["no SAUA uncertainty cache", "casa precompute --data"])
    assert not list((tmp_path / "out").rglob("*.ckpt"))


# ----------------------------------------------------------------------------- 4. training and checkpoints
@pytest.fixture(scope="module")
def trained_run(tiny_dataset, tmp_path_factory) -> Path:
    """config.yml of a 3-step casa-monosdf run on `tiny`."""
    from casa_plugin.cli import main

    out = tmp_path_factory.mktemp("run")
    code = main([str(a) for a in train_argv(tiny_dataset, out, "--max-num-iterations", "3", "--steps-per-save", "3")])
    assert code == 0
    return out / tiny_dataset.name / "casa-monosdf" / "run" / "config.yml"


def copy_run(config: Path, tmp_path: Path) -> Path:
    dst = tmp_path / "run"
    shutil.copytree(config.parent, dst)
    return dst / "config.yml"


def _empty_newer(models: Path) -> None:
    (models / "step-000000009.ckpt").write_bytes(b"")


def _nan_parameters(models: Path) -> None:
    import torch

    path = sorted(models.glob("step-*.ckpt"))[-1]
    state = torch.load(path, map_location="cpu", weights_only=True)
    for name, value in state["pipeline"].items():
        if value.is_floating_point():
            value.fill_(float("nan"))
    torch.save(state, path)


def _only_unreadable(models: Path) -> None:
    for path in models.glob("step-*.ckpt"):
        path.write_bytes(path.read_bytes()[:100])


def _no_surface(models: Path) -> None:
    """The SDF output of the geometry MLP's last layer made the constant +1: no zero level set anywhere."""
    import torch

    path = sorted(models.glob("step-*.ckpt"))[-1]
    state = torch.load(path, map_location="cpu", weights_only=True)
    last = max(int(k.split(".glin")[1].split(".")[0]) for k in state["pipeline"] if ".field.glin" in k)
    state["pipeline"][f"_model.field.glin{last}.weight_g"][0] = 0.0
    state["pipeline"][f"_model.field.glin{last}.bias"][0] = 1.0
    torch.save(state, path)


CHECKPOINT_CASES = [
    # (id, change of nerfstudio_models/, exit status, words on stderr)
    ("empty-newer-checkpoint", _empty_newer, 0, ["skipping unreadable checkpoint", "step-000000009.ckpt"]),
    ("nan-parameters", _nan_parameters, 2, ["NaN/Inf values", "diverged"]),
    ("no-readable-checkpoint", _only_unreadable, 2, ["no readable checkpoint", "step-000000002.ckpt"]),
    # a result, not a crash: its own exit status (NO_SURFACE_EXIT_CODE), which casa ablate records as F = 0
    ("no-surface", _no_surface, exit_codes.NO_SURFACE, ["no surface", "step 2"]),
]


@pytest.mark.slow
@pytest.mark.parametrize("case", CHECKPOINT_CASES, ids=[c[0] for c in CHECKPOINT_CASES])
def test_extract_mesh_checkpoints(case, trained_run, tmp_path, capsys):
    config = copy_run(trained_run, tmp_path)
    case[1](config.parent / "nerfstudio_models")
    code, out, err = run_casa(["extract-mesh", "--load-config", config, "--resolution", "16", "--output",
                               tmp_path / "mesh.ply"], capsys)
    if case[2] == 0:
        assert code == 0, err[-3000:]
        assert "step-000000002.ckpt (step 2" in out
        for word in case[3]:
            assert word in err
    else:
        assert_one_clear_line(code, err, case[2], case[3])


@pytest.mark.slow
def test_resume_skips_an_unreadable_newer_checkpoint(trained_run, tiny_dataset, tmp_path, capsys):
    import torch

    config = copy_run(trained_run, tmp_path)
    models = config.parent / "nerfstudio_models"
    _empty_newer(models)
    code, out, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "1",
                                         "--steps-per-save", "1", "--load-dir", models, timestamp="resumed"), capsys)
    assert code == 0, err[-3000:]
    assert "step-000000009.ckpt" in out + err and "skipping unreadable checkpoint" in out + err
    resumed = tmp_path / "out" / tiny_dataset.name / "casa-monosdf" / "resumed" / "nerfstudio_models"
    state = torch.load(resumed / "step-000000003.ckpt", map_location="cpu", weights_only=True)
    assert state["step"] == 3  # continued from step 2
    # none readable: one clear line
    _only_unreadable(models)
    code, out, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "1",
                                         "--load-dir", models, timestamp="again"), capsys)
    assert_one_clear_line(code, err, 2, ["--load-dir", "no readable checkpoint"])


@pytest.mark.slow
def test_non_finite_loss_stops_training_and_writes_no_checkpoint(tiny_dataset, tmp_path, capsys, monkeypatch):
    """A loss that turns NaN (a NaN weight is refused as a setting, so the loss itself is made NaN here)."""
    from casa_plugin.ns.model import CasaMonoSDFModel

    original = CasaMonoSDFModel.get_loss_dict

    def nan_eikonal(self, *args, **kwargs):
        losses = original(self, *args, **kwargs)
        losses["eikonal_loss"] = losses["eikonal_loss"] * float("nan")
        return losses

    monkeypatch.setattr(CasaMonoSDFModel, "get_loss_dict", nan_eikonal)
    code, out, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "3"), capsys)
    assert_one_clear_line(code, err, 3, ["training stopped", "non-finite loss at step 0", "eikonal_loss"])
    assert not list((tmp_path / "out").rglob("*.ckpt"))


@pytest.mark.parametrize("flags, words", [
    (["--pipeline.model.caladt.lattice-fill-every", "0"], ["lattice-fill-every", ">= 1", "got 0"]),
    (["--pipeline.model.caladt.lattice-refresh", "0"], ["lattice-refresh", ">= 1"]),
    (["--pipeline.model.caladt.tau-0", "0.7"], ["caladt.tau-0 must be below --pipeline.model.caladt.tau-1", "0.7"]),
])
def test_bad_caladt_settings_are_one_line_before_training(flags, words, tiny_dataset, tmp_path, capsys):
    code, _, err = run_casa(train_argv(tiny_dataset, tmp_path / "out", "--max-num-iterations", "2", *flags,
                                       method="casa-sdf"), capsys)
    assert_one_clear_line(code, err, exit_codes.REFUSED, words)
    assert not list((tmp_path / "out").rglob("*.ckpt"))


def _fake_trainer(tmp_path: Path, value: float):
    """A CasaTrainer with just what its checks and save_checkpoint touch."""
    from types import SimpleNamespace

    import torch

    from casa_plugin.ns.trainer import CasaTrainer

    trainer = CasaTrainer.__new__(CasaTrainer)
    module = torch.nn.Linear(2, 1)
    with torch.no_grad():
        module.weight.fill_(value)
    module.weight.grad = torch.full_like(module.weight, value)
    trainer.pipeline = module
    trainer.local_rank = 0
    trainer.checkpoint_dir = tmp_path / "models"
    trainer.optimizers = SimpleNamespace(optimizers={}, schedulers={})
    trainer.grad_scaler = SimpleNamespace(state_dict=lambda: {})
    trainer.config = SimpleNamespace(save_only_latest_checkpoint=True)
    return trainer


def test_non_finite_gradient_is_named(tmp_path):
    import torch

    from casa_plugin.ns.trainer import NonFiniteTrainingError

    trainer = _fake_trainer(tmp_path, float("inf"))
    trainer.mixed_precision = False
    with pytest.raises(NonFiniteTrainingError, match=r"non-finite gradient at step 7 .*first: weight.*rgb_loss = 0.5"):
        trainer._check_finite(7, {"rgb_loss": torch.tensor(0.5)})
    # a non-finite loss is named first, whatever the gradients
    with pytest.raises(NonFiniteTrainingError, match=r"non-finite loss at step 7: eikonal_loss = nan"):
        trainer._check_finite(7, {"rgb_loss": torch.tensor(0.5), "eikonal_loss": torch.tensor(float("nan"))})
    finite = _fake_trainer(tmp_path, 1.0)
    finite.mixed_precision = False
    finite._check_finite(7, {"rgb_loss": torch.tensor(0.5)})  # finite: no error
    # under mixed precision the scaler owns non-finite gradients (it skips the step): only the losses are checked
    trainer.mixed_precision = True
    trainer._check_finite(7, {"rgb_loss": torch.tensor(0.5)})


def test_checkpoint_write_is_atomic_and_never_non_finite(tmp_path, monkeypatch):
    import torch

    from casa_plugin.ns.trainer import NonFiniteTrainingError

    good = _fake_trainer(tmp_path, 1.0)
    good.save_checkpoint(4)
    models = tmp_path / "models"
    assert [p.name for p in models.iterdir()] == ["step-000000004.ckpt"]

    def killed_mid_write(obj, f, *args, **kwargs):
        f.write(b"partial")
        raise KeyboardInterrupt  # what a kill during the write leaves behind

    monkeypatch.setattr(torch, "save", killed_mid_write)
    with pytest.raises(KeyboardInterrupt):
        good.save_checkpoint(8)
    monkeypatch.undo()
    assert [p.name for p in models.iterdir()] == ["step-000000004.ckpt"]  # no partial step-8, no temporary
    assert torch.load(models / "step-000000004.ckpt", weights_only=True)["step"] == 4

    with pytest.raises(NonFiniteTrainingError, match=r"NaN/Inf values in 1 tensor.*step-000000012.ckpt was not written"):
        _fake_trainer(tmp_path, float("nan")).save_checkpoint(12)
    assert [p.name for p in models.iterdir()] == ["step-000000004.ckpt"]


# ----------------------------------------------------------------------------- 5. evaluation
def _gt(data: Path) -> Path:
    return data / "gt_mesh.ply"


def _scaled_mesh(factor: float):
    def make(data: Path, tmp: Path) -> Path:
        import trimesh

        mesh = trimesh.load(_gt(data), process=False)
        centre = mesh.vertices.mean(axis=0)
        mesh.vertices = (mesh.vertices - centre) * factor + centre
        out = tmp / f"scaled_{factor:.3f}.ply"
        mesh.export(out)
        return out
    return make


def _point_cloud(data: Path, tmp: Path) -> Path:
    import trimesh

    out = tmp / "points.ply"
    trimesh.PointCloud(trimesh.load(_gt(data), process=False).vertices).export(out)
    return out


@dataclass
class EvalCase:
    id: str
    flags: List[str]
    code: int
    words: List[str]
    mesh: Optional[Callable[[Path, Path], Path]] = None
    data_change: Optional[Callable[[Path], None]] = None


EVAL_CASES = [
    EvalCase("threshold-nan", ["--threshold", "nan"], 2, ["--threshold must be a finite number > 0"]),
    EvalCase("threshold-zero", ["--threshold", "0"], 2, ["--threshold must be a finite number > 0"]),
    EvalCase("threshold-negative", ["--threshold", "-0.05"], 2, ["--threshold must be a finite number > 0"]),
    EvalCase("downsample-zero", ["--downsample", "0"], 2, ["--downsample must be a finite number > 0"]),
    EvalCase("num-samples-zero", ["--num-samples", "0"], 2, ["--num-samples must be a finite number > 0"]),
    EvalCase("tsdf-voxel-inf", ["--tsdf-voxel", "inf"], 2, ["--tsdf-voxel must be a finite number > 0"]),
    EvalCase("tsdf-trunc-negative", ["--tsdf-trunc", "-1"], 2, ["--tsdf-trunc must be a finite number > 0"]),
    EvalCase("threshold-over-diagonal", ["--threshold", "100"], 0,
             ["warning: --threshold 100.0 m exceeds the GT's bounding-box diagonal"]),
    EvalCase("point-cloud-scannet", [], 0, ["scannet protocol"], mesh=_point_cloud),
    EvalCase("double-scale-no-data", [], 0, ["warning: the mesh's extent is 1.65x the GT's", "--data"],
             mesh=_scaled_mesh(1.65)),
    EvalCase("inverse-scale-no-data", [], 0, ["warning: the mesh's extent is 0.606x the GT's", "--data"],
             mesh=_scaled_mesh(1 / 1.65)),
    EvalCase("render-scale-over-16k", ["--data", "DATA", "--cull", "refuse", "--render-scale", "1000"], 2,
             ["--render-scale 1000.0", "16384"]),
    EvalCase("nan-camera-with-data", ["--data", "DATA"], 2, ["frames[3].camtoworld", "NaN"],
             data_change=set_c2w(3, nan_entry)),
]


@pytest.mark.parametrize("case", EVAL_CASES, ids=[c.id for c in EVAL_CASES])
def test_eval_parameters_and_inputs(case: EvalCase, scene, tmp_path, capsys):
    if case.data_change:
        case.data_change(scene)
    mesh = case.mesh(scene, tmp_path) if case.mesh else _gt(scene)
    flags = [str(scene) if f == "DATA" else f for f in case.flags]
    code, out, err = run_casa(["eval", "--mesh", mesh, "--gt", _gt(scene), "--protocol", "scannet",
                               "--output", tmp_path / "eval.json", *flags], capsys)
    if case.code == 0:
        assert code == 0, err[-3000:]
        for word in case.words:
            assert word in out, (word, out[-3000:])
        assert json.loads((tmp_path / "eval.json").read_text())["metrics"]["fscore"] >= 0
    else:
        assert_one_clear_line(code, err, case.code, case.words)
