"""GPU-ready without a GPU: bench/device_audit.py finds no device-less tensor factory in casa's code and at most
one host sync per steady training step (per-sample xi: plus its near-surface compaction), a bfloat16 autocast step
is finite with CALADT's xi and SAUA's weights in float32; the audit itself catches what it looks for; the hash grid
uses tinycudann when it imports and says which backend it chose."""

from __future__ import annotations

import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "bench"))
try:
    import device_audit
finally:
    sys.path.pop(0)


@pytest.fixture(scope="module")
def findings(tiny_with_caches, tmp_path_factory):
    return device_audit.run_audit(tiny_with_caches, tmp_path_factory.mktemp("audit"), steps=12)


def test_no_device_less_factory_and_one_host_sync_per_step(findings):
    assert findings["K"] == 0, findings["factories"]
    assert findings["S"] <= 1, findings["casa_steady_syncs"]
    assert findings["S"] == 1  # the step-end read: the finite check (and the lattice's count) is seen
    assert [s["where"].split(":")[0] for s in findings["casa_steady_syncs"]
            if not s["where"].startswith(device_audit.COMPACTION)] == ["casa_plugin/ns/step_end.py"]
    # the paper's per-sample xi adds exactly its near-surface compaction
    assert findings["S_per_sample"] == 2
    assert [w.split(":")[0] for w in findings["per_sample_extra"]] == ["casa_plugin/core/caladt.py"]
    assert device_audit.ok(findings)
    # every setting trained and the mesh was extracted under the audit
    assert all(run["exit"] == 0 for run in findings["runs"]["settings"].values())
    assert findings["runs"]["extraction_exit"] == 0
    # nerfstudio's own per-step syncs are named (its camera ray generation and NeuS's metrics)
    assert {s["where"].split(":")[0] for s in findings["other_steady_syncs"]} >= {"nerfstudio/models/neus.py"}


def test_a_bf16_autocast_step_is_finite_with_xi_and_the_weights_in_float32(findings):
    bf16 = findings["runs"]["settings"]["bf16"]
    assert findings["bf16_finite"] and bf16["losses_finite"]
    assert findings["bf16_results"].get("bf16", 0) > 100  # autocast did run the MLPs in bfloat16
    assert findings["bf16_results"].get("lattice", 0) == 0
    assert bf16["dtypes"]["xi"] == bf16["dtypes"]["psi"] == bf16["dtypes"]["prior_weights"] == "torch.float32"


def _run_as_casa_code(source: str, env: dict) -> None:
    """Run ``source`` as if it were a line of casa_plugin (the audit attributes calls by the caller's file)."""
    exec(compile(source, device_audit.CASA_DIR + "/_audit_probe.py", "exec"), env)


def test_the_audit_catches_a_device_less_factory_and_a_sync_on_a_device_tensor():
    audit = device_audit.DeviceAudit()
    audit.setting = "probe"
    audit.trainer = type("T", (), {"step": 3})()
    on_gpu, on_host = torch.ones(4), torch.ones(4)
    device_audit.mark_on_device(on_gpu)
    with audit:
        _run_as_casa_code("a = torch.zeros(3)\nb = torch.zeros(3, device='cpu')\n"
                          "x = on_gpu * 2\nx.sum().item()\non_host.sum().item()\ny = x[x > 1]\n",
                          {"torch": torch, "on_gpu": on_gpu, "on_host": on_host})
    assert [(w.split(":")[0], n) for (_, w, n) in audit.factories] == [("casa_plugin/_audit_probe.py", "zeros")]
    calls = audit.syncs[("probe", 3)]
    assert sorted(n for (_, _, n) in calls) == ["__getitem__", "item"]  # the host tensor's item is not a sync


def test_the_hash_grid_uses_tinycudann_when_it_imports(monkeypatch, capsys):
    from nerfstudio.field_components.spatial_distortions import SceneContraction

    from casa_plugin.ns import field as field_module
    from casa_plugin.ns.field import CasaSDFFieldConfig

    built = []

    class FakeTcnnEncoding(torch.nn.Module):
        def __init__(self, **kwargs):
            super().__init__()
            built.append(kwargs)
            self.levels, self.features = kwargs["num_levels"], kwargs["features_per_level"]

        def get_out_dim(self):
            return self.levels * self.features

    monkeypatch.setattr(field_module, "_SAID", set())
    small = dict(use_grid_feature=True, num_levels=4, log2_hashmap_size=10, max_res=64, num_layers=2, hidden_dim=16,
                 geo_feat_dim=8, num_layers_color=2, hidden_dim_color=16)
    monkeypatch.setattr(field_module, "tcnn_available", lambda: False)
    field = CasaSDFFieldConfig(**small).setup(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=2,
                                              spatial_distortion=SceneContraction(order=float("inf")))
    assert type(field.encoding.grid).__name__ == "HashGrid" and not built
    assert "casa: hash grid: pure PyTorch (tinycudann is not importable)" in capsys.readouterr().out
    monkeypatch.setattr(field_module, "tcnn_available", lambda: True)
    monkeypatch.setattr(field_module, "HashEncoding", FakeTcnnEncoding)
    field = CasaSDFFieldConfig(**small).setup(aabb=torch.tensor([[-1.0] * 3, [1.0] * 3]), num_images=2,
                                              spatial_distortion=SceneContraction(order=float("inf")))
    assert isinstance(field.encoding.grid, FakeTcnnEncoding)
    assert built[0]["implementation"] == "tcnn" and built[0]["num_levels"] == 4
    assert "casa: hash grid: tinycudann (grid-implementation auto)" in capsys.readouterr().out
