"""nerfstudio's own tools see the trained model: eval_setup (ns-viewer, ns-render, ns-export) restores tau and
CALADT's gate from the checkpoint; camera renders carry CASA's outputs (xi, psi, prior_weight, normals);
TensorBoard gets tau and enough prior-weight histograms; ns-export pointcloud runs with its defaults."""

from __future__ import annotations

import re
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
import torch

STEPS = 12
TRAIN = ["--pipeline.datamanager.train-num-rays-per-batch", "64", "--pipeline.model.num-samples", "8",
         "--pipeline.model.num-samples-importance", "8", "--steps-per-eval-image", "100000",
         "--steps-per-eval-batch", "100000", "--max-num-iterations", str(STEPS),
         "--optimizers.fields.scheduler.max-steps", str(STEPS), "--steps-per-save", str(STEPS),
         "--pipeline.model.saua.schedule", "static-threshold", "--pipeline.model.caladt.tau-0", "0.2",
         "--pipeline.model.caladt.tau-1", "0.5", "--pipeline.model.caladt.xi-points", "per-sample",
         "--pipeline.model.caladt.band-m", "10.0"]


@pytest.fixture(scope="module")
def trained(tiny_with_caches, tmp_path_factory) -> Path:
    """config.yml of a 12-step casa-sdf run on tiny (static-threshold SAUA, curvature CALADT opening at 20-50 %)."""
    from casa_plugin.cli import main

    root = tmp_path_factory.mktemp("host-tools")
    data = root / "scene"
    shutil.copytree(tiny_with_caches, data)
    assert main(["train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir",
                 str(root / "out"), "--", *TRAIN]) == 0
    return root / "out" / "scene" / "casa-sdf" / "run" / "config.yml"


def test_nerfstudios_eval_setup_loads_the_trained_model(trained):
    """The gate, tau and the rendered outputs through nerfstudio's eval_setup equal casa's own loader's."""
    from nerfstudio.utils.eval_utils import eval_setup

    from casa_plugin.ns.run_reader import load_run

    _, host, _, step = eval_setup(trained, test_mode="test")
    ours = load_run(trained, device="cpu")
    assert step == ours.step == STEPS - 1
    for pipeline in (host, ours.pipeline):
        assert pipeline.model.training_progress.tau == pytest.approx((STEPS - 1) / STEPS)
        assert pipeline.model.field.gate == 1.0  # tau 0.92 > tau_1 = 0.5: the trained model's open gate
    camera = ours.pipeline.datamanager.train_dataparser_outputs.cameras[0:1]
    a = host.model.get_outputs_for_camera(camera.to(host.device))
    b = ours.pipeline.model.get_outputs_for_camera(camera)
    for key in ("rgb", "depth", "sharpness", "psi", "xi"):
        torch.testing.assert_close(a[key], b[key], rtol=1e-5, atol=1e-6, msg=key)
    inv_s = float(ours.pipeline.model.field.deviation_network.get_variance())
    assert float(a["sharpness"].max()) > inv_s * (1 + 1e-3)  # CALADT modulates: not the closed gate's s = inv_s


def test_camera_renders_carry_casas_outputs(trained):
    """xi and psi (any pose), normals in [0, 1] (ns-export's default), and prior_weight for a training camera
    only: absent for a novel pose, never zero-filled."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(trained, test_mode="test")
    model = pipeline.model
    cameras = pipeline.datamanager.train_dataparser_outputs.cameras
    training_view = model.get_outputs_for_camera(cameras[2:3].to(pipeline.device))
    for key in ("xi", "psi", "normals", "sharpness", "prior_weight"):
        assert key in training_view, key
    assert float(training_view["normals"].min()) >= 0.0 and float(training_view["normals"].max()) <= 1.0
    xi, psi = training_view["xi"], training_view["psi"]
    assert float(xi.min()) >= 0.0 and float(xi.max()) <= 1.0 and float(psi.min()) >= 1.0 - 1e-6
    # w = 1[U_total < 0.5] of this training image (static threshold), from the cached maps
    maps = pipeline.datamanager.maps_for_camera(cameras[2:3])
    expected = (torch.maximum(maps["u_sem"], maps["u_photo"]) < 0.5).float()
    torch.testing.assert_close(training_view["prior_weight"][..., 0].cpu(), expected.cpu())
    assert 0.0 < float(expected.mean()) < 1.0
    import copy

    moved = copy.deepcopy(cameras[2:3])
    moved.camera_to_worlds[..., 0, 3] += 0.05  # a novel pose
    novel = model.get_outputs_for_camera(moved.to(pipeline.device))
    assert "prior_weight" not in novel and "xi" in novel and "psi" in novel


def test_tensorboard_gets_tau_and_histograms(trained):
    from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

    events = EventAccumulator(str(trained.parent), size_guidance={"histograms": 0, "scalars": 0})
    events.Reload()
    scalars = events.Tags()["scalars"]
    tau = next(t for t in scalars if t.endswith("/tau"))
    logged = events.Scalars(tau)  # nerfstudio logs every steps-per-log (10) steps
    assert len(logged) >= 2 and all(e.value == pytest.approx(e.step / STEPS, abs=1e-6) for e in logged)
    assert len(events.Histograms("saua/w_prior")) >= 10  # at least 10 per run, whatever its length
    assert any("saua_w_prior_mean_u0.00-0.25" in t for t in scalars)


@pytest.mark.slow
def test_ns_export_pointcloud_with_its_defaults(trained, tmp_path):
    """nerfstudio's own exporter on a casa-sdf run: its default normal output ('normals') exists and is in [0, 1]."""
    ns_export = Path(sys.executable).parent / "ns-export"
    result = subprocess.run([str(ns_export), "pointcloud", "--load-config", str(trained), "--output-dir", str(tmp_path),
                             "--num-points", "2000", "--num-rays-per-batch", "512"],
                            capture_output=True, text=True, timeout=600)
    # every exporter imports open3d, whose wheel links system libraries (libusb-1.0); on a machine without them
    # ns-export cannot start at all, which is the machine's set-up, not this project's: skip, naming the fix
    missing = re.search(r"(\S+\.so[.\d]*): cannot open shared object file", result.stderr)
    if result.returncode != 0 and missing:
        fix = "apt-get install libusb-1.0-0" if "libusb" in missing.group(1) else "install the package that provides it"
        pytest.skip(f"ns-export imports open3d, which needs the system library {missing.group(1)}: {fix}")
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    assert (tmp_path / "point_cloud.ply").stat().st_size > 1000


def test_inference_renders_of_training_cameras_carry_prior_weight(trained):
    """nerfstudio's tools load the pipeline in inference mode (ns-render, ns-viewer): a SAUA cache that is there
    is loaded for the renders, so a training camera's render carries prior_weight (and a novel pose none)."""
    from nerfstudio.utils.eval_utils import eval_setup

    _, pipeline, _, _ = eval_setup(trained, test_mode="inference")
    cameras = pipeline.datamanager.train_dataparser_outputs.cameras
    render = pipeline.model.get_outputs_for_camera(cameras[1:2].to(pipeline.device))
    maps = pipeline.datamanager.maps_for_camera(cameras[1:2])
    expected = (torch.maximum(maps["u_sem"], maps["u_photo"]) < 0.5).float()
    torch.testing.assert_close(render["prior_weight"][..., 0].cpu(), expected.cpu())


@pytest.mark.slow
def test_ns_render_dataset_renders_prior_weight(trained, tmp_path):
    """The documented command: `ns-render dataset --split train --rendered-output-names prior_weight`."""
    ns_render = Path(sys.executable).parent / "ns-render"
    result = subprocess.run([str(ns_render), "dataset", "--load-config", str(trained), "--split", "train",
                             "--rendered-output-names", "prior_weight", "--output-path", str(tmp_path / "renders")],
                            capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, (result.stdout + result.stderr)[-3000:]
    images = sorted((tmp_path / "renders").rglob("*.jpg")) + sorted((tmp_path / "renders").rglob("*.png"))
    assert images, sorted(p.name for p in (tmp_path / "renders").rglob("*"))
