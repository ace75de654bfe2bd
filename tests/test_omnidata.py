"""Omnidata DPT-Hybrid (casa_plugin.omnidata): the official checkpoints' key layout, strict loading,
shapes, and `casa priors --depth-normal omnidata` on a square synthetic scene.

No real weights exist here: the model's own randomly initialised state dict, saved the way the
official Lightning checkpoints are (``{'state_dict': {'model.' + key: tensor}}``), stands in."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from casa_plugin.omnidata.model import DPTHybrid, OmnidataCheckpointError, load_omnidata, predict, tile_offsets

#: (key, shape) facts of the official layout (after Lightning's "model." prefix)
LAYOUT = {
    "pretrained.model.cls_token": (1, 1, 768),
    "pretrained.model.pos_embed": (1, 577, 768),
    "pretrained.model.patch_embed.backbone.stem.conv.weight": (64, 3, 7, 7),
    "pretrained.model.patch_embed.backbone.stages.2.blocks.8.conv3.weight": (1024, 256, 1, 1),
    "pretrained.model.patch_embed.proj.weight": (768, 1024, 1, 1),
    "pretrained.model.blocks.11.attn.qkv.weight": (2304, 768),
    "pretrained.model.head.weight": (1000, 768),
    "pretrained.act_postprocess3.0.project.0.weight": (768, 1536),
    "pretrained.act_postprocess3.3.weight": (768, 768, 1, 1),
    "pretrained.act_postprocess4.4.weight": (768, 768, 3, 3),
    "scratch.layer1_rn.weight": (256, 256, 3, 3),
    "scratch.layer2_rn.weight": (256, 512, 3, 3),
    "scratch.layer3_rn.weight": (256, 768, 3, 3),
    "scratch.layer4_rn.weight": (256, 768, 3, 3),
    "scratch.refinenet4.resConfUnit1.conv1.weight": (256, 256, 3, 3),
    "scratch.refinenet1.out_conv.weight": (256, 256, 1, 1),
    "scratch.output_conv.0.weight": (128, 256, 3, 3),
    "scratch.output_conv.2.weight": (32, 128, 3, 3),
    "scratch.output_conv.4.weight": (1, 32, 1, 1),
}


@pytest.fixture(scope="module")
def depth_model():
    torch.manual_seed(0)
    return DPTHybrid("depth").eval()


@pytest.fixture(scope="module")
def normal_model():
    torch.manual_seed(1)
    return DPTHybrid("normal").eval()


def lightning(model) -> dict:
    return {"state_dict": {f"model.{k}": v.clone() for k, v in model.state_dict().items()}, "epoch": 3}


def test_state_dict_layout(depth_model, normal_model):
    sd = depth_model.state_dict()
    for key, shape in LAYOUT.items():
        assert key in sd, key
        assert tuple(sd[key].shape) == shape, (key, tuple(sd[key].shape))
    # the ResNet taps have no reassemble parameters; no BatchNorm in the fusion blocks; no readout 1, 2
    assert not any(k.startswith(("pretrained.act_postprocess1", "pretrained.act_postprocess2")) for k in sd)
    assert not any("running_mean" in k for k in sd if k.startswith("scratch."))
    assert sum(v.numel() for v in sd.values()) == pytest.approx(123.1e6, rel=0.01)  # DPT-Hybrid: 123M
    assert tuple(normal_model.state_dict()["scratch.output_conv.4.weight"].shape) == (3, 32, 1, 1)
    assert set(normal_model.state_dict()) == set(sd)


def test_strict_loading_from_a_lightning_checkpoint_file(depth_model, tmp_path):
    path = tmp_path / "omnidata_dpt_depth_v2.ckpt"
    torch.save(lightning(depth_model), path)
    loaded = load_omnidata(path, task="depth")
    x = torch.rand(1, 3, 64, 64)
    with torch.no_grad():
        assert torch.equal(loaded(x), depth_model(x))
    assert not loaded.training and loaded.task == "depth"

    # casa priors --checkpoint FOLDER finds the official file name (only the depth model here)
    from casa_plugin.cli import main
    from casa_plugin.synth import generate_dataset

    data = generate_dataset(tmp_path / "scene", preset="tiny", seed=2, width=32, height=32, num_views=2,
                            verbose=False)
    assert main(["priors", "--data", str(data), "--depth-normal", "omnidata", "--checkpoint", str(tmp_path),
                 "--device", "cpu"]) == 0
    meta = json.loads((data / "meta_data.json").read_text())
    assert meta["casa_priors"]["depth_checkpoint"] == str(path) and meta["casa_priors"]["normal_checkpoint"] is None
    assert np.load(data / meta["frames"][0]["mono_depth_path"]).shape == (32, 32)


def test_loading_refuses_what_does_not_match(depth_model, normal_model):
    ckpt = lightning(depth_model)
    with pytest.raises(OmnidataCheckpointError, match="is the Omnidata depth model, expected the normal"):
        load_omnidata(ckpt, task="normal")
    state = dict(ckpt["state_dict"])
    del state["model.scratch.refinenet2.out_conv.bias"]
    state["model.scratch.extra.weight"] = torch.zeros(1)
    state["model.pretrained.act_postprocess3.3.weight"] = torch.zeros(768, 768, 3, 3)
    with pytest.raises(OmnidataCheckpointError) as err:
        load_omnidata({"state_dict": state})
    text = str(err.value)
    assert "missing keys (1): scratch.refinenet2.out_conv.bias" in text
    assert "unexpected keys (1): scratch.extra.weight" in text
    assert "pretrained.act_postprocess3.3.weight (768, 768, 3, 3) != (768, 768, 1, 1)" in text
    with pytest.raises(OmnidataCheckpointError, match="does not exist"):
        load_omnidata("/nonexistent/omnidata_dpt_normal_v2.ckpt")
    # a bare state dict (no Lightning wrapper, no prefix) loads too
    assert load_omnidata(normal_model.state_dict(), task="normal").task == "normal"


def test_shapes_and_output_range(depth_model, normal_model):
    x = torch.rand(1, 3, 64, 96)
    with torch.no_grad():
        taps = depth_model.pretrained(x)
        assert [t.shape[1] for t in taps] == [256, 512, 768, 768]
        assert [tuple(t.shape[-2:]) for t in taps] == [(16, 24), (8, 12), (4, 6), (2, 3)]
        assert tuple(depth_model(x).shape) == (1, 1, 64, 96) and float(depth_model(x).min()) >= 0
        assert tuple(normal_model(x).shape) == (1, 3, 64, 96)
    with pytest.raises(ValueError, match="multiples of 32"):
        depth_model(torch.rand(1, 3, 50, 64))
    rgb = (torch.rand(40, 40, 3) * 255).to(torch.uint8)
    d, n = predict(depth_model, rgb, size=64), predict(normal_model, rgb, size=64)
    assert d.shape == (40, 40) and n.shape == (3, 40, 40)
    assert float(n.min()) >= 0 and float(n.max()) <= 1


class AffineTiles(torch.nn.Module):
    """A stand-in network whose depth output is a different positive affine map of the input's red
    channel on every call (the affine ambiguity of a monocular depth network), and whose 'normal'
    output is its input."""

    def __init__(self, task: str):
        super().__init__()
        self.task = task
        self.p = torch.nn.Parameter(torch.zeros(1))
        self.gen = torch.Generator().manual_seed(0)
        self.calls = 0

    def forward(self, x):
        self.calls += 1
        if self.task == "normal":
            return x
        a, b = 0.2 + torch.rand(2, generator=self.gen)
        return a * (x[:, :1] * 0.5 + 0.5) * 0.5 + b * 0.1  # input normalised with mean/std 0.5


def test_tiles_cover_non_square_images_and_align_depth():
    assert tile_offsets(53, 32, 16) == [0, 10, 21] and tile_offsets(32, 32, 16) == [0]
    h, w = 48, 80
    u, v = np.meshgrid(np.linspace(0, 1, w), np.linspace(0, 1, h))
    red = 0.2 + 0.6 * (0.5 + 0.5 * np.sin(3 * u) * np.cos(2 * v))
    rgb = torch.from_numpy(np.stack([red, 1 - red, 0.5 * np.ones_like(red)], -1)).float()
    depth_net, normal_net = AffineTiles("depth"), AffineTiles("normal")
    d = predict(depth_net, rgb, size=32, min_overlap=16).numpy().astype(np.float64)
    n = predict(normal_net, rgb, size=32, min_overlap=16).numpy()
    assert depth_net.calls == 3 and d.shape == (h, w) and n.shape == (3, h, w)
    # the stitched depth is ONE affine map of the true signal although each tile had its own
    a = np.stack([red.ravel(), np.ones(red.size)], 1)
    fit = np.linalg.lstsq(a, d.ravel(), rcond=None)[0]
    assert fit[0] > 0 and np.max(np.abs(a @ fit - d.ravel())) < 0.02 * np.ptp(d)
    assert np.max(np.abs(n[0] - red)) < 0.03  # blended tiles reproduce the (resized) input


def test_casa_priors_omnidata_writes_the_canonical_priors(depth_model, normal_model, tmp_path, capsys):
    from casa_plugin.cli import main
    from casa_plugin.dataset.validate import validate_dataset
    from casa_plugin.omnidata.run import write_omnidata_priors
    from casa_plugin.synth import generate_dataset

    data = generate_dataset(tmp_path / "square", preset="tiny", seed=1, width=48, height=48, num_views=3,
                            verbose=False)
    record = write_omnidata_priors(data, models={"depth": depth_model, "normal": normal_model}, input_size=64)
    assert record["source"] == "omnidata"
    meta = json.loads((data / "meta_data.json").read_text())
    for f in meta["frames"]:
        assert f["mono_depth_path"].startswith("mono_priors/") and f["mono_normal_path"].startswith("mono_priors/")
        n = np.load(data / f["mono_normal_path"])
        assert n.shape == (3, 48, 48) and n.dtype == np.float32 and 0 <= n.min() and n.max() <= 1
    validate_dataset(data)
    assert "next:" in capsys.readouterr().out
    # non-square images (64x48): tiles
    wide = generate_dataset(tmp_path / "wide", preset="tiny", seed=1, width=64, height=48, num_views=2, verbose=False)
    record = write_omnidata_priors(wide, models={"normal": normal_model}, input_size=32)
    assert "tiles" in record["tiles"]
    meta = json.loads((tmp_path / "wide" / "meta_data.json").read_text())
    assert np.load(tmp_path / "wide" / meta["frames"][0]["mono_normal_path"]).shape == (3, 48, 64)
    # the CLI names a missing checkpoint
    assert main(["priors", "--data", str(data), "--depth-normal", "omnidata",
                 "--depth-checkpoint", str(tmp_path / "missing.ckpt")]) == 2
    assert "does not exist" in capsys.readouterr().err
