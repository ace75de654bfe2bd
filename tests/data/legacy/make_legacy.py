"""How the legacy fixtures of this folder were written (README.md): kept as a record, not re-run.

Usage (from the repository root, with the code of the commit named in README.md):
``python tests/data/legacy/make_legacy.py OUT``; then ``OUT/scene`` and ``OUT/run`` are the fixtures.
"""

import json
import shutil
import sys
from pathlib import Path

import yaml

from casa_plugin.cli import main as casa_main
from casa_plugin.saua_cache import PrecomputeOptions, precompute
from casa_plugin.synth import generate_dataset

out = Path(sys.argv[1]).absolute()
data = out / "scene"
generate_dataset(data, preset="tiny", seed=0, width=32, num_views=4, verbose=False)
for name in ("gt_mesh.ply", "gt_mesh_parts.npz"):  # not read when loading; the largest files
    (data / name).unlink()
precompute(data, PrecomputeOptions(kappa="synthetic", source_views=2))
flags = ["--pipeline.datamanager.train-num-rays-per-batch", "32", "--pipeline.model.num-samples", "8",
         "--pipeline.model.num-samples-importance", "8", "--steps-per-eval-image", "100000",
         "--steps-per-eval-batch", "100000", "--steps-per-eval-all-images", "100000",
         "--max-num-iterations", "2", "--optimizers.fields.scheduler.max-steps", "2",
         "--optimizers.fields.scheduler.warm-up-end", "1", "--steps-per-save", "2",
         "--pipeline.model.sdf-field.num-levels", "2", "--pipeline.model.sdf-field.log2-hashmap-size", "8",
         "--pipeline.model.sdf-field.hidden-dim", "16", "--pipeline.model.sdf-field.geo-feat-dim", "8",
         "--pipeline.model.sdf-field.hidden-dim-color", "16",
         "--pipeline.model.sdf-field.max-res", "32", "--pipeline.model.sdf-field.base-res", "8",
         "--pipeline.model.saua.schedule", "uniform",
         "--pipeline.model.caladt.tau-0", "0.2", "--pipeline.model.caladt.tau-1", "0.5", "--vis", "tensorboard"]
assert casa_main(["train", "--method", "casa-sdf", "--recipe", "cpu", "--data", str(data), "--output-dir",
                  str(out / "outputs"), "--experiment-name", "legacy", "--timestamp", "run", "--", *flags]) == 0
run = out / "run"
shutil.move(out / "outputs" / "legacy" / "casa-sdf" / "run", run)
shutil.rmtree(out / "outputs")
for p in list(run.iterdir()):
    if p.name not in ("config.yml", "nerfstudio_models"):
        shutil.rmtree(p) if p.is_dir() else p.unlink()
# relative paths: the test points them at its own copy
config = yaml.load((run / "config.yml").read_text(), Loader=yaml.Loader)
config.pipeline.datamanager.data = Path("scene")
config.output_dir = Path("outputs")
(run / "config.yml").write_text(yaml.dump(config))
manifest_path = data / "casa_uncertainty" / "manifest.json"
manifest = json.loads(manifest_path.read_text())
manifest["data_dir"] = "scene"
manifest_path.write_text(json.dumps(manifest, indent=1, sort_keys=True) + "\n")
