"""AngMF (casa_plugin.angmf): shapes, the official checkpoint's key layout, strict loading.

No real weights exist here: the model's own (random) state dict stands in for a checkpoint."""

from __future__ import annotations

import math

import pytest
import torch

from casa_plugin.angmf import AngMF, AngMFCheckpointError, expected_angular_error, load_angmf, predict_normal_kappa
from casa_plugin.angmf.model import AngMFDecoder, activate, detect_architecture

#: (key, shape) facts of the official AngMF checkpoints' layout
LAYOUT = {
    "decoder.conv2.weight": (2048, 2048, 1, 1),
    "decoder.up1._net.0.weight": (1024, 2224, 3, 3),
    "decoder.up1._net.3.weight": (1024, 1024, 3, 3),
    "decoder.up2._net.0.weight": (512, 1088, 3, 3),
    "decoder.up3._net.0.weight": (256, 552, 3, 3),
    "decoder.up4._net.0.weight": (128, 280, 3, 3),
    "decoder.out_conv_res8.weight": (4, 512, 3, 3),
    "decoder.out_conv_res4.0.weight": (128, 516, 1),
    "decoder.out_conv_res2.0.weight": (128, 260, 1),
    "decoder.out_conv_res1.0.weight": (128, 132, 1),
    "decoder.out_conv_res1.6.weight": (4, 128, 1),
    "encoder.original_model.conv_stem.weight": (48, 3, 3, 3),
    "encoder.original_model.blocks.0.0.conv_dw.weight": (48, 1, 3, 3),
    "encoder.original_model.blocks.4.0.conv_pwl.weight": (176, 768, 1, 1),
    "encoder.original_model.conv_head.weight": (2048, 512, 1, 1),
    "encoder.original_model.bn2.running_var": (2048,),
}


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return AngMF("BN").eval()


def test_state_dict_layout(model):
    sd = model.state_dict()
    for key, shape in LAYOUT.items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, (key, tuple(sd[key].shape))
    assert not any("classifier" in k or "global_pool" in k for k in sd)
    assert "decoder.up1._net.1.running_mean" in sd and detect_architecture(sd) == "BN"
    gn = AngMFDecoder("GN").state_dict()
    assert "up1._net.1.running_mean" not in gn and "up1._net.1.weight" in gn
    assert detect_architecture({f"decoder.{k}": v for k, v in gn.items()}) == "GN"
    # TF-style encoder: BN eps 1e-3
    assert model.encoder.original_model.bn1.eps == pytest.approx(1e-3)


def test_shapes_and_kappa_range(model):
    x = torch.randn(1, 3, 64, 96)
    with torch.no_grad():
        taps = model.encoder(x)
        assert [t.shape[1] for t in taps] == [24, 40, 64, 176, 2048]
        assert [t.shape[-2:] for t in taps] == [(32, 48), (16, 24), (8, 12), (4, 6), (2, 3)]
        outs = model.decoder(taps)
    assert [tuple(o.shape) for o in outs] == [(1, 4, 8, 12), (1, 4, 16, 24), (1, 4, 32, 48), (1, 4, 64, 96)]
    for o in outs:
        assert torch.allclose(o[:, :3].norm(dim=1), torch.ones(1, *o.shape[-2:]), atol=1e-4)
        assert float(o[:, 3].min()) > 0.01
    with pytest.raises(ValueError):
        model(torch.randn(1, 3, 50, 96))
    # inference on an image of another size: outputs come back at the image's resolution
    rgb = (torch.rand(45, 70, 3) * 255).to(torch.uint8)
    normal, kappa = predict_normal_kappa(model, rgb, input_size=(64, 96))
    assert normal.shape == (3, 45, 70) and kappa.shape == (45, 70) and kappa.dtype == torch.float32
    assert float(kappa.min()) > 0.01


def test_activation_and_expected_error():
    raw = torch.tensor([[[3.0]], [[0.0]], [[4.0]], [[-50.0]]])[None]  # (1, 4, 1, 1)
    out = activate(raw)
    assert torch.allclose(out[0, :3, 0, 0], torch.tensor([0.6, 0.0, 0.8]))
    assert float(out[0, 3]) == pytest.approx(0.01, abs=1e-6)  # elu(-50) + 1 + 0.01 = 0.01
    assert float(activate(torch.tensor([[[[0.0]], [[0.0]], [[1.0]], [[2.0]]]]))[0, 3]) == pytest.approx(3.01)
    deg = [math.degrees(float(expected_angular_error(torch.tensor(k)))) for k in (1.0, 5.0, 10.0, 30.0)]
    assert deg == pytest.approx([64.8, 22.0, 11.4, 3.8], abs=0.1)


def test_fake_checkpoint_loads_strictly_with_and_without_module_prefix(model, tmp_path):
    sd = model.state_dict()
    plain, prefixed = tmp_path / "plain.pt", tmp_path / "dataparallel.pt"
    torch.save({"model": sd, "iter": 0}, plain)
    torch.save({"model": {f"module.{k}": v for k, v in sd.items()}, "iter": 0}, prefixed)
    x = torch.randn(1, 3, 64, 64)
    with torch.no_grad():
        reference = model(x)
    for path in (plain, prefixed):
        loaded = load_angmf(path, device="cpu")
        assert loaded.architecture == "BN" and not loaded.training
        for k, v in loaded.state_dict().items():
            assert torch.equal(v, sd[k]), k
        with torch.no_grad():
            assert torch.allclose(loaded(x), reference, atol=1e-5)
    # counters that old checkpoints may lack are the only keys allowed to be absent
    no_counters = {k: v for k, v in sd.items() if not k.endswith("num_batches_tracked")}
    assert load_angmf({"model": no_counters, "iter": 7}).architecture == "BN"


def test_wrong_checkpoint_gives_clear_errors(model, tmp_path):
    sd = dict(model.state_dict())
    missing = dict(sd)
    missing.pop("decoder.out_conv_res1.6.weight")
    missing["decoder.extra_head.weight"] = torch.zeros(1)
    with pytest.raises(AngMFCheckpointError) as err:
        load_angmf({"model": missing, "iter": 0})
    msg = str(err.value)
    assert "missing keys (1): decoder.out_conv_res1.6.weight" in msg
    assert "unexpected keys (1): decoder.extra_head.weight" in msg
    bad_shape = dict(sd)
    bad_shape["decoder.conv2.bias"] = torch.zeros(7)
    with pytest.raises(AngMFCheckpointError, match=r"shape mismatches \(1\): decoder.conv2.bias \(7,\)"):
        load_angmf({"model": bad_shape})
    with pytest.raises(AngMFCheckpointError, match="does not exist"):
        load_angmf(tmp_path / "absent.pt")
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"not a checkpoint")
    with pytest.raises(AngMFCheckpointError, match="junk.pt: not a readable PyTorch checkpoint"):
        load_angmf(junk)
    with pytest.raises(AngMFCheckpointError, match="decoder type"):
        load_angmf({"model": {"encoder.x": torch.zeros(1)}})
