"""The host functions that casa restates or depends on line by line are pinned to nerfstudio 1.1.5.

Each row names a nerfstudio function, the casa code that copies, restates or wraps it, and the
hash of its normalised source (comments, docstrings and formatting dropped: ``ast.unparse`` of
the parsed function). When nerfstudio is upgraded and one of them changes, this test fails
with "re-check <casa code> against the host" instead of the copy drifting silently; after the
re-check, the new hash goes into the row.
"""

from __future__ import annotations

import ast
import hashlib
import importlib
import inspect
import textwrap

import pytest

#: (host function "module:Qualified.name", the casa code that follows it, normalised-source hash)
PINS = [
    ("nerfstudio.engine.trainer:Trainer.train_iteration",
     "casa_plugin.ns.trainer.CasaTrainer.train_iteration (the host's step plus the finiteness checks)",
     "bfd1d040fdb823a9"),
    ("nerfstudio.engine.trainer:Trainer.save_checkpoint",
     "casa_plugin.ns.trainer.CasaTrainer.save_checkpoint (the same state dict, written atomically)",
     "bbdbdbcc0ceb40da"),
    ("nerfstudio.engine.trainer:Trainer._load_checkpoint",
     "casa_plugin.ns.trainer.CasaTrainer._load_checkpoint (the same restore order, weights-only reads)",
     "61c3986317a4efc3"),
    ("nerfstudio.engine.trainer:Trainer.train",
     "casa_plugin.ns.trainer.CasaTrainer.train and casa_plugin.ns.resume (Ctrl-C reaches casa; steps left on resume)",
     "4c8afa34172a39cf"),
    ("nerfstudio.model_components.ray_samplers:NeuSSampler.generate_ray_samples",
     "casa_plugin.ns.model.CasaMonoSDFModel._sample_and_forward_reusing_sdf (the up-sampling loop restated)",
     "828ae03705b51c15"),
    ("nerfstudio.models.base_surface_model:SurfaceModel.sample_and_forward_field",
     "casa_plugin.ns.model.CasaMonoSDFModel._sample_and_forward_reusing_sdf (the same outputs)",
     "80478a53b8a9009e"),
    ("nerfstudio.models.base_surface_model:SurfaceModel.populate_modules",
     "casa_plugin.ns.model._offline_lpips (replaces the LPIPS constructor it calls)",
     "b0c0e6aa7e02ac58"),
    ("nerfstudio.fields.sdf_field:SDFField.forward_geonetwork",
     "casa_plugin.ns.field.CasaSDFField.geometry_and_gradient (the same operations, with the gradient)",
     "d37bb8879bd8eaea"),
    ("nerfstudio.fields.sdf_field:SDFField.get_outputs",
     "casa_plugin.ns.field.CasaSDFField.outputs_from_geometry (the rest of get_outputs restated)",
     "71dcf9ac2c668b78"),
    ("nerfstudio.fields.sdf_field:SDFField.get_colors",
     "casa_plugin.ns.mesh_colors.field_vertex_colors (its arguments and evaluation-mode embedding)",
     "14d7ccd49c4e6bca"),
    ("nerfstudio.pipelines.base_pipeline:VanillaPipeline.__init__",
     "casa_plugin.ns.pipeline.CasaPipeline.__init__ (the DDP wrap restated without device ids)",
     "b0cb461589303c10"),
    ("nerfstudio.pipelines.base_pipeline:VanillaPipeline.load_pipeline",
     "casa_plugin.ns.pipeline.CasaPipeline.load_pipeline (the state keys it strips and restores)",
     "65536b889664dc26"),
    ("nerfstudio.data.pixel_samplers:PixelSampler.sample_method",
     "casa_plugin.ns.data.SingleImagePixelSampler.sample_method (the host's draw, from one image)",
     "521c6493b5c7e0e1"),
    ("nerfstudio.data.pixel_samplers:PixelSampler.collate_image_dataset_batch",
     "casa_plugin.ns.data.SingleImagePixelSampler.collate_image_dataset_batch (the batch's image_idx)",
     "9740ed76b17f1aba"),
]


def normalised_hash(source: str) -> str:
    """sha256 (16 hex digits) of the function's source without comments, docstrings or formatting."""
    tree = ast.parse(textwrap.dedent(source))
    for node in ast.walk(tree):
        body = getattr(node, "body", None)
        if (isinstance(body, list) and body and isinstance(body[0], ast.Expr)
                and isinstance(body[0].value, ast.Constant) and isinstance(body[0].value.value, str)):
            node.body = body[1:] or [ast.Pass()]
    return hashlib.sha256(ast.unparse(tree).encode()).hexdigest()[:16]


def host_function(dotted: str):
    module, qualified = dotted.split(":")
    obj = importlib.import_module(module)
    for part in qualified.split("."):
        obj = getattr(obj, part)
    return obj


@pytest.mark.parametrize("host, casa_code, pinned", PINS, ids=[p[0].split(":")[1] for p in PINS])
def test_host_function_is_the_pinned_one(host, casa_code, pinned):
    actual = normalised_hash(inspect.getsource(host_function(host)))
    assert actual == pinned, (f"nerfstudio's {host} changed (normalised source {actual}, pinned {pinned}): re-check "
                              f"{casa_code} against the host, then pin the new hash in tests/test_host_pins.py")


def casa_objects(casa_code: str) -> list:
    """The casa objects a row's casa-code text names ("a.b.C.method and a.d (why)"), each imported; AssertionError
    naming the dotted path that cannot be found."""
    found = []
    for dotted in casa_code.split(" (")[0].split(" and "):
        parts = dotted.split(".")
        for cut in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module(".".join(parts[:cut]))
            except ImportError:
                continue
            for part in parts[cut:]:
                assert hasattr(obj, part), f"{dotted}: {part} is gone (the row names code that no longer exists)"
                obj = getattr(obj, part)
            found.append(obj)
            break
        else:
            raise AssertionError(f"{dotted} cannot be imported")
    return found


def test_pinned_casa_code_exists():
    """Every row names casa code that exists: a module, class or function of casa_plugin (not just any object)."""
    assert len(PINS) >= 10
    for _, casa_code, _ in PINS:
        objects = casa_objects(casa_code)
        assert objects, casa_code
        assert all(d.startswith("casa_plugin.") for d in casa_code.split(" (")[0].split(" and ")), casa_code
        for obj in objects:
            assert inspect.ismodule(obj) or callable(obj), (casa_code, obj)


def test_a_row_naming_code_that_is_gone_fails():
    with pytest.raises(AssertionError, match="is gone"):
        casa_objects("casa_plugin.ns.trainer.CasaTrainer.no_such_method (renamed)")
    with pytest.raises(AssertionError, match="cannot be imported"):
        casa_objects("no_such_package.module.function")
    assert casa_objects("casa_plugin.ns.resume (a module)")[0].__name__ == "casa_plugin.ns.resume"


def test_the_hash_sees_code_but_not_comments_or_docstrings():
    base = "def f(x):\n    '''doc'''\n    return x + 1\n"
    assert normalised_hash(base) == normalised_hash("def f(x):  # note\n    '''other doc'''\n\n    return (x + 1)\n")
    assert normalised_hash(base) != normalised_hash("def f(x):\n    '''doc'''\n    return x + 2\n")
    assert normalised_hash(base) != normalised_hash("def f(x, y=0):\n    '''doc'''\n    return x + 1\n")
