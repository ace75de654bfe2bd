"""Entry points, --help, the light import, and robustness to a broken optional dependency."""

from __future__ import annotations

import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

BIN = Path(sys.executable).parent


def _run(args, env=None, timeout=300):
    return subprocess.run(args, capture_output=True, text=True, timeout=timeout, env=env)


def _broken_tinycudann_env(folder: Path) -> dict:
    """An environment in which ``import tinycudann`` fails as it does without a CUDA driver."""
    fake = folder / "tinycudann"
    fake.mkdir(exist_ok=True)
    (fake / "__init__.py").write_text("raise ImportError('libcuda.so.1: cannot open shared object file')\n")
    return dict(os.environ, PYTHONPATH=f"{folder}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")


@pytest.fixture(scope="module")
def help_outputs(tmp_path_factory):
    """The ``--help`` runs of this file, started at once (each is import-bound and single-threaded, so
    they overlap on the cores instead of queueing): name -> CompletedProcess."""
    env_broken = _broken_tinycudann_env(tmp_path_factory.mktemp("broken_tcnn"))
    commands = {"ns-train": ([str(BIN / "ns-train"), "--help"], None),
                "casa-monosdf": ([str(BIN / "ns-train"), "casa-monosdf", "--help"], None),
                "casa-sdf": ([str(BIN / "ns-train"), "casa-sdf", "--help"], None),
                "broken-tcnn": ([str(BIN / "ns-train"), "--help"], env_broken)}
    procs = {name: subprocess.Popen(args, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env)
             for name, (args, env) in commands.items()}
    results = {}
    for name, proc in procs.items():
        stdout, stderr = proc.communicate(timeout=300)
        results[name] = subprocess.CompletedProcess(proc.args, proc.returncode, stdout, stderr)
    return results


@pytest.fixture(scope="module")
def ns_train_help(help_outputs):
    return help_outputs["ns-train"]


def test_ns_train_lists_casa_monosdf(ns_train_help):
    assert ns_train_help.returncode == 0, ns_train_help.stderr
    assert "casa-monosdf" in ns_train_help.stdout and "casa-sdf" in ns_train_help.stdout
    assert "nerfacto" in ns_train_help.stdout  # the other methods are still there


def test_method_help_documents_every_casa_option(help_outputs):
    out = help_outputs["casa-monosdf"]
    assert out.returncode == 0, out.stderr
    text = " ".join(out.stdout.split())
    for flag, doc in [
        ("--pipeline.model.normal-loss {cosine,l1-cos}", "|1 - n_hat.N|"),
        ("--pipeline.model.depth-loss {median-l1,scale-shift}", "median scaling"),
        ("--pipeline.model.cos-anneal-end INT", "cos-anneal"),
        ("--pipeline.model.sdf-field.grid-implementation {auto,tcnn,torch}", "pure-PyTorch"),
        ("--pipeline.model.lpips-alexnet-weights", "nothing is downloaded"),
        ("--pipeline.datamanager.dataparser.eval-every INT", "k-th"),
    ]:
        assert flag in text, flag
        assert doc in text, doc


def test_entry_points_are_registered():
    from importlib.metadata import entry_points

    methods = {ep.name: ep.value for ep in entry_points(group="nerfstudio.method_configs")}
    parsers = {ep.name: ep.value for ep in entry_points(group="nerfstudio.dataparser_configs")}
    assert methods["casa-monosdf"] == "casa_plugin.ns.method_configs:casa_monosdf"
    assert methods["casa-sdf"] == "casa_plugin.ns.method_configs:casa_sdf"
    # the one declaration of the names (casa_plugin.ns.methods) is what pyproject.toml registers
    from casa_plugin.ns.method_configs import METHOD_FACTORIES
    from casa_plugin.ns.methods import METHODS

    assert {name for name, value in methods.items() if value.startswith("casa_plugin.")} == set(METHODS)
    assert tuple(METHOD_FACTORIES) == METHODS
    assert parsers["casa-data"] == "casa_plugin.ns.data:casa_dataparser"
    spec = entry_points(group="nerfstudio.method_configs")["casa-monosdf"].load()
    assert spec.config.method_name == "casa-monosdf"


def test_casa_sdf_help_documents_caladt_and_saua(help_outputs):
    out = help_outputs["casa-sdf"]
    assert out.returncode == 0, out.stderr
    text = re.sub(r",\s+", ",", " ".join(out.stdout.replace("│", " ").split()))  # undo the help box's wrapping
    for flag in ("--pipeline.model.caladt.lambda-h", "--pipeline.model.caladt.alpha-h", "--pipeline.model.caladt.tau-0",
                 "--pipeline.model.caladt.tau-1", "--pipeline.model.caladt.signal {curvature,angmf,fixed,constant}",
                 "--pipeline.model.saua.schedule {annealing,uniform,static-threshold,inverse-uncertainty,early-release,"
                 "mass-preserving,early-strength}",
                 "--pipeline.model.saua.sources {both,sem,photo}", "--pipeline.datamanager.uncertainty {auto,on,off}",
                 "--pipeline.model.caladt.xi-constant", "--pipeline.model.saua.lambda-base"):
        assert flag in text, flag
    assert "lambda_base exp(-eta tau / (1 - U_total + eps))" in text


def test_import_casa_plugin_is_light():
    code = "import sys, casa_plugin; print(sorted(m for m in ('torch','nerfstudio','trimesh','cv2','skimage') if m in sys.modules))"
    out = _run([sys.executable, "-c", code])
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "[]"


def test_casa_help_lists_subcommands():
    out = _run([str(BIN / "casa"), "--help"])
    assert out.returncode == 0, out.stderr
    for sub in ("synth", "train", "extract-mesh", "demo"):
        assert sub in out.stdout


def test_broken_tinycudann_does_not_break_ns_train(tmp_path, help_outputs):
    """A tinycudann that fails to import (e.g. no CUDA driver) breaks neither ns-train nor our field."""
    env = _broken_tinycudann_env(tmp_path)
    out = help_outputs["broken-tcnn"]
    assert out.returncode == 0, out.stderr
    assert "casa-monosdf" in out.stdout and "nerfacto" in out.stdout
    code = textwrap.dedent(
        """
        import torch
        from nerfstudio.field_components.spatial_distortions import SceneContraction
        from casa_plugin.ns.field import CasaSDFFieldConfig
        f = CasaSDFFieldConfig(use_grid_feature=True, log2_hashmap_size=10, num_levels=4, num_layers=2,
                               hidden_dim=16, geo_feat_dim=7).setup(
            aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=1,
            spatial_distortion=SceneContraction(order=float('inf')))
        print(type(f.encoding.grid).__name__, getattr(f.encoding.grid, 'tcnn_encoding', None) is None)
        """
    )
    out = _run([sys.executable, "-c", code], env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split()[-2:] == ["HashGrid", "True"]  # the plugin's pure-PyTorch grid
