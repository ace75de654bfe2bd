"""Files written by an earlier casa-sdf still load: a SAUA cache and a casa-sdf run (config.yml +
checkpoint) from ``tests/data/legacy/`` (see its README: written once, never regenerated).

The cache layout (manifest, ``<stem>_u_sem.npy`` / ``<stem>_u_photo.npy``), the class paths that
nerfstudio's ``config.yml`` names, and the checkpoint's parameter names are what moving code
around must not change.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest

LEGACY = Path(__file__).parent / "data" / "legacy"


@pytest.fixture()
def legacy(tmp_path) -> Path:
    """A copy of the fixtures (new mtimes: the cache's fingerprints fall back to sha1), with the run's
    dataset path pointed at the copy."""
    import yaml

    root = tmp_path / "legacy"
    shutil.copytree(LEGACY, root)
    config_path = root / "run" / "config.yml"
    config = yaml.load(config_path.read_text(), Loader=yaml.Loader)
    config.pipeline.datamanager.data = root / "scene"
    config.output_dir = root / "outputs"
    config_path.write_text(yaml.dump(config))
    return root


def test_legacy_cache_loads_with_its_maps(legacy):
    from casa_plugin.saua.cache import dataset_cache

    cache, rgbs = dataset_cache(legacy / "scene")  # checks versions, cameras, fingerprints, sha1 of the maps
    assert cache.u_sem.shape == cache.u_photo.shape == (4, 24, 32)
    folder = legacy / "scene" / "casa_uncertainty"
    for i, rgb in enumerate(rgbs):
        for key in ("u_sem", "u_photo"):
            stored = np.load(folder / f"{rgb.stem}_{key}.npy", allow_pickle=False)
            np.testing.assert_array_equal(getattr(cache, key)[i], stored)
    assert cache.manifest["kappa_0"] > 0


def test_legacy_cache_is_current_for_precompute(legacy):
    """Re-running the pre-computation with the recorded options recomputes no map: today's cache keys
    (parameters, input fingerprints, cameras, source views) are those the legacy cache recorded."""
    from casa_plugin.saua import PrecomputeOptions, precompute

    folder = legacy / "scene" / "casa_uncertainty"
    before = {p.name: p.read_bytes() for p in folder.glob("*.npy")}
    lines = []
    manifest = precompute(legacy / "scene", PrecomputeOptions(kappa="synthetic", source_views=2, device="cpu"),
                          log=lines.append)
    assert lines[-1].startswith("done: 4 images (0 computed, 4 cached)"), lines
    assert {p.name: p.read_bytes() for p in folder.glob("*.npy")} == before
    assert manifest["complete"]


def test_legacy_run_loads_every_parameter(legacy):
    import torch

    from casa_plugin.ns.run_reader import load_run

    run = load_run(legacy / "run" / "config.yml", device="cpu")
    assert run.step == 1 and run.max_num_iterations == 2
    from casa_plugin.ns.pipeline import START_STEP_KEY, TOTAL_STEPS_KEY

    saved = torch.load(run.checkpoint, map_location="cpu", weights_only=True)["pipeline"]
    now = run.pipeline.state_dict()
    # a checkpoint written today carries the run's total steps (tau's denominator) and the step tau counts from;
    # the legacy one does not, and casa's loader takes the total from the config and counts from 0, as it trained
    assert int(now.pop(TOTAL_STEPS_KEY)) == 2 and TOTAL_STEPS_KEY not in saved
    assert int(now.pop(START_STEP_KEY)) == 0 and START_STEP_KEY not in saved
    assert run.pipeline.model.training_progress.tau == 0.5  # step 1 of 2
    # nerfstudio loads non-strictly after a strict failure: the names must match exactly here
    assert sorted(now) == sorted(saved)
    for key, value in saved.items():
        torch.testing.assert_close(now[key], value, rtol=0, atol=0, msg=key)


def test_legacy_run_trains_a_step_with_the_legacy_cache(legacy):
    """The training-mode pipeline (the uncertainty datamanager reads the legacy cache) takes a step."""
    import torch
    import yaml

    from casa_plugin.ns.run_reader import load_run

    run = load_run(legacy / "run" / "config.yml", device="cpu")
    config = yaml.load((legacy / "run" / "config.yml").read_text(), Loader=yaml.Loader)
    pipeline = config.pipeline.setup(device="cpu", test_mode="val")
    pipeline.model.set_total_steps(config.max_num_iterations)
    pipeline.load_pipeline(run.pipeline.state_dict(), run.step)
    assert pipeline.datamanager.train_maps()["u_sem"].shape == (4, 24, 32)
    torch.manual_seed(0)
    _, loss_dict, _ = pipeline.get_train_loss_dict(run.step + 1)
    loss = sum(loss_dict.values())
    assert torch.isfinite(loss)
