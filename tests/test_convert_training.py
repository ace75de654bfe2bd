"""The README's "Your own data" walk-throughs, command by command, on data written here from a
`casa synth` scene: each converted dataset trains 20 steps of casa-sdf on CPU and meshes.

Differences from the README, for speed and because no network weights exist here: SAUA's kappa
comes from `--kappa dir` (the scene's simulated kappa) instead of AngMF weights, images stay
64x48 (`--size none`), and training is 20 steps with few rays."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from test_convert_monosdf import write_monosdf_scan
from test_convert_nerfstudio import M_PER_UNIT, write_capture

TINY = ["--max-num-iterations", "20", "--steps-per-save", "20",
        "--pipeline.datamanager.train-num-rays-per-batch", "128",
        "--pipeline.model.num-samples", "16", "--pipeline.model.num-samples-importance", "16",
        "--steps-per-eval-image", "100000", "--steps-per-eval-batch", "100000", "--steps-per-eval-all-images", "100000",
        "--optimizers.fields.scheduler.max-steps", "20"]


def kappa_dir(src: Path, data: Path, out: Path) -> Path:
    """``<rgb-stem>_kappa.npy`` per image of ``data`` (what `casa precompute --kappa dir` reads),
    from the synthetic scene's simulated kappa (frames in the same order)."""
    out.mkdir()
    meta_src = json.loads((src / "meta_data.json").read_text())
    meta = json.loads((data / "meta_data.json").read_text())
    for f, g in zip(meta["frames"], meta_src["frames"]):
        shutil.copyfile(src / g["kappa_path"], out / f"{Path(f['rgb_path']).stem}_kappa.npy")
    return out


def train_and_mesh(casa, src: Path, data: Path, tmp_path: Path, capsys) -> dict:
    """casa precompute, casa train (casa-sdf, 20 steps), casa extract-mesh --vertex-colors."""
    assert casa(["precompute", "--data", str(data), "--kappa", "dir", "--kappa-dir",
                 str(kappa_dir(src, data, tmp_path / "kappas")), "--threads", "1"]) == 0
    assert casa(["train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir",
                 str(tmp_path / "outputs"), "--", *TINY]) == 0
    config = next((tmp_path / "outputs").rglob("config.yml"))
    ckpts = sorted(config.parent.glob("nerfstudio_models/step-*.ckpt"))
    assert [c.name for c in ckpts] == ["step-000000019.ckpt"]
    assert casa(["extract-mesh", "--load-config", str(config), "--resolution", "32", "--vertex-colors",
                 "--output", str(tmp_path / "mesh.ply")]) == 0
    assert "metric GT frame" in capsys.readouterr().out
    import trimesh

    mesh = trimesh.load(tmp_path / "mesh.ply", process=False)
    colors = np.asarray(mesh.visual.vertex_colors)
    assert colors.shape == (len(mesh.vertices), 4) and np.ptp(colors[:, :3]) > 0  # coloured, not one flat colour
    return json.loads((data / "meta_data.json").read_text())


@pytest.fixture()
def src(tiny_dataset, tmp_path) -> Path:
    out = tmp_path / "src"
    shutil.copytree(tiny_dataset, out)
    return out


@pytest.mark.slow
def test_monosdf_scan_walkthrough_trains_casa_sdf(src, tmp_path, capsys):
    from casa_plugin.cli import main as casa

    write_monosdf_scan(src, tmp_path / "scan")
    # casa convert monosdf SCAN --output DATA
    assert casa(["convert", "monosdf", str(tmp_path / "scan"), "--output", str(tmp_path / "data")]) == 0
    assert "next:" in capsys.readouterr().out
    meta = train_and_mesh(casa, src, tmp_path / "data", tmp_path, capsys)
    assert meta["casa_convert"]["source"] == "monosdf"


@pytest.mark.slow
def test_nerfstudio_capture_walkthrough_trains_casa_sdf(src, tmp_path, capsys):
    from casa_plugin.cli import main as casa

    write_capture(src, tmp_path / "cap", depth=False)
    # casa convert nerfstudio CAPTURE --output DATA (images kept at 64x48: the priors below are at that size)
    assert casa(["convert", "nerfstudio", str(tmp_path / "cap"), "--output", str(tmp_path / "data"),
                 "--size", "none", "--scale", str(M_PER_UNIT)]) == 0
    assert "casa priors --data" in capsys.readouterr().out
    # an estimator's output folder: the scene's simulated priors, as (H, W, 3) normals in [-1, 1]
    est = tmp_path / "estimator"
    est.mkdir()
    meta_src = json.loads((src / "meta_data.json").read_text())
    for i, f in enumerate(meta_src["frames"]):
        n = np.load(src / f["mono_normal_path"]) * 2.0 - 1.0
        np.save(est / f"{i:06d}_normal.npy", np.transpose(n, (1, 2, 0)).astype(np.float32))
        shutil.copyfile(src / f["mono_depth_path"], est / f"{i:06d}_depth.npy")
    # casa priors --data DATA --from-dir PRIORS
    assert casa(["priors", "--data", str(tmp_path / "data"), "--from-dir", str(est)]) == 0
    assert "casa precompute" in capsys.readouterr().out
    meta = train_and_mesh(casa, src, tmp_path / "data", tmp_path, capsys)
    assert meta["has_mono_prior"] is True and meta["casa_priors"]["normal"]["range"] == "signed"


def test_readme_walkthrough_commands_parse():
    """Every `casa ...` line of the README's "Your own data" code blocks is a valid command line."""
    import shlex

    from casa_plugin.cli import build_parser

    text = (Path(__file__).resolve().parents[1] / "README.md").read_text()
    section = text.split("## Your own data", 1)[1].split("\n## ", 1)[0]
    blocks = section.split("```bash")[1:]
    lines = [ln.strip().lstrip("#").strip() for b in blocks for ln in b.split("```", 1)[0].splitlines()]
    commands = [shlex.split(ln.split("  #", 1)[0]) for ln in lines if ln.startswith("casa ")]
    assert {c[1] for c in commands} >= {"convert", "priors", "precompute", "extract-mesh"}
    parser = build_parser()
    for argv in commands:
        args = parser.parse_args(argv[1:])
        assert callable(args.func), argv
