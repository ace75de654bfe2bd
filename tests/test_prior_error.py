"""casa report priors: the depth prior's error against sensor depth after a per-image scale and shift,
and its split into a smooth global part and a local part (casa_plugin.evaluation.prior_error)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from casa_plugin.cli import main as casa_main
from casa_plugin.core.scale_shift import affine_fit
from casa_plugin.evaluation.prior_error import align_scale_shift, dataset_prior_depth_error, low_frequency, summarise


def test_align_scale_shift_hand_computed():
    # D_s = (1, 2, 3, 5), D_p = (0, 1, 2, 3): a = Sxy / Sxx = 6.5 / 5 = 1.3, b = 2.75 - 1.3 * 1.5 = 0.8
    e = align_scale_shift(np.array([[0.0, 1.0, 2.0, 3.0]]), np.array([[1.0, 2.0, 3.0, 5.0]]), trim=0.0)
    np.testing.assert_allclose(e, [[-0.2, 0.1, 0.4, -0.3]], atol=1e-12)
    s = summarise([e], degree=0)  # e has mean 0: a constant explains none of it
    assert s.median_m == pytest.approx(0.25) and s.pixels == 4 and s.low_frequency_share == pytest.approx(0.0, abs=1e-12)
    assert s.rms_m == pytest.approx(np.sqrt((0.04 + 0.01 + 0.16 + 0.09) / 4))


def test_affine_fit_weighted_hand_computed():
    # x = (0, 1, 2), y = (0, 1, 4): alpha = Sxy / Sxx = 4 / 2 = 2, beta = 5/3 - 2 * 1 = -1/3
    x, y = np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 4.0])
    assert affine_fit(x, y) == pytest.approx((2.0, -1.0 / 3.0))
    # weight 0 drops the third point: the line through (0, 0) and (1, 1); a weight scales the point's residual
    assert affine_fit(x, y, np.array([1.0, 1.0, 0.0])) == pytest.approx((1.0, 0.0), abs=1e-12)
    # weights (1, 1, 2) count the third squared residual 4 times; the normal equations
    # [17 9; 9 6] (alpha, beta) = (33, 17) give alpha = 45 / 21 = 15 / 7, beta = -8 / 21
    assert affine_fit(x, y, np.array([1.0, 1.0, 2.0])) == pytest.approx((15.0 / 7.0, -8.0 / 21.0))


def test_pixels_without_sensor_depth_take_no_part():
    prior = np.array([[0.0, 1.0, 2.0, 3.0, 100.0]])
    sensor = np.array([[1.0, 2.0, 3.0, 5.0, 0.0]])  # the last pixel has no measurement: it must not drag the fit
    e = align_scale_shift(prior, sensor, trim=0.0)
    np.testing.assert_allclose(e[0, :4], [-0.2, 0.1, 0.4, -0.3], atol=1e-12)
    assert np.isnan(e[0, 4])
    with pytest.raises(ValueError, match="cannot be fitted"):
        align_scale_shift(np.ones((2, 2)), np.ones((2, 2)))  # a constant prior has no scale


def test_trimmed_fit_is_not_tilted_by_a_gross_error():
    sensor = np.linspace(1.0, 4.0, 40).reshape(4, 10)
    prior = (sensor - 0.8) / 1.3
    prior[1, 3] += 2.0  # one pixel the prior gets badly wrong
    plain = align_scale_shift(prior, sensor, trim=0.0)
    trimmed = align_scale_shift(prior, sensor)
    others = np.ones(sensor.shape, dtype=bool)
    others[1, 3] = False
    assert np.abs(plain[others]).max() > 0.05  # plain least squares spreads the error over the image
    np.testing.assert_allclose(trimmed[others], 0.0, atol=1e-9)
    assert trimmed[1, 3] == pytest.approx(2.6)  # the error itself, x the scale 1.3


def test_smooth_part_is_the_polynomial_and_ignores_holes():
    v, u = np.mgrid[0:20, 0:30]
    uu, vv = 2 * u / 29 - 1, 2 * v / 19 - 1
    e = 0.3 + 0.1 * uu - 0.2 * uu * vv + 0.05 * vv ** 3
    e[5:9, 10:20] = np.nan
    low = low_frequency(e, degree=3)
    assert np.isnan(low[6, 12])
    np.testing.assert_allclose(low[np.isfinite(e)], e[np.isfinite(e)], atol=1e-9)
    assert summarise([e - 0.3]).low_frequency_share == pytest.approx(1.0)
    # degree 1 cannot hold the cubic and the product term: part of it is local then
    assert 0.0 < summarise([e - 0.3], degree=1).low_frequency_share < 1.0


def _room_depth(h=60, w=80):
    v, u = np.mgrid[0:h, 0:w]
    return 2.0 + 0.5 * u / w + 0.3 * v / h


def test_global_bias_and_local_errors_are_told_apart():
    d = _room_depth()
    w = d.shape[1]
    u = np.arange(w)[None, :]
    bent = (d + 0.2 * (2 * u / (w - 1) - 1) ** 2) * 0.5 + 0.1       # a bent room, then scale + shift
    spiky = d * 0.5 + 0.1
    spiky[::7, ::9] += 0.4                                            # isolated wrong pixels (edges, thin parts)
    smooth = summarise([align_scale_shift(bent, d)])
    local = summarise([align_scale_shift(spiky, d)])
    assert smooth.low_frequency_share > 0.99
    assert local.low_frequency_share < 0.1
    assert local.local_rms_m > 5 * local.low_frequency_rms_m


def test_cli_on_a_synthetic_scene_in_metres(scene, tmp_path):
    out = tmp_path / "priors.json"
    assert casa_main(["report", "priors", "--data", str(scene), "--output", str(out)]) == 0
    first = json.loads(out.read_text())
    meta = json.loads((scene / "meta_data.json").read_text())
    assert first["images"] == len(meta["frames"])
    # the share of wrong-prior pixels, recomputed from the masks casa synth wrote (1 where the prior is wrong)
    masks = sorted(scene.rglob("*_prior_error.npy"))
    assert len(masks) == len(meta["frames"])
    wrong = np.concatenate([np.load(m, allow_pickle=False).ravel() for m in masks])
    assert set(np.unique(wrong)) <= {0, 1} and 0 < wrong.mean() < 1
    assert first["wrong_prior_share"] == pytest.approx(float(wrong.mean()), rel=1e-9)
    assert 0 < first["median_m"] <= first["p90_m"] and 0 <= first["low_frequency_share"] <= 1
    # the residual is in metres: a worldtogt twice as large doubles every length
    meta["worldtogt"] = (np.asarray(meta["worldtogt"]) @ np.diag([2.0, 2.0, 2.0, 1.0])).tolist()
    (scene / "meta_data.json").write_text(json.dumps(meta))
    doubled = dataset_prior_depth_error(scene)
    assert doubled.median_m == pytest.approx(2 * first["median_m"], rel=1e-6)
    assert doubled.low_frequency_share == pytest.approx(first["low_frequency_share"], rel=1e-6)


def test_cli_refuses_a_dataset_without_sensor_depth(scene, capsys):
    meta = json.loads((scene / "meta_data.json").read_text())
    meta["has_sensor_depth"] = False
    for frame in meta["frames"]:
        frame.pop("sensor_depth_path", None)
    (scene / "meta_data.json").write_text(json.dumps(meta))
    assert casa_main(["report", "priors", "--data", str(scene)]) == 2
    assert "no frame has both a depth prior" in capsys.readouterr().err


def test_reference_mesh_stands_in_for_sensor_depth(scene, tmp_path):
    # casa synth's sensor depth is the GT mesh's z-depth: rendered as the reference, it gives the same numbers,
    # also once the dataset has no sensor depth at all (the case the option is for)
    with_sensor = dataset_prior_depth_error(scene)
    meta = json.loads((scene / "meta_data.json").read_text())
    meta["has_sensor_depth"] = False
    for frame in meta["frames"]:
        frame.pop("sensor_depth_path", None)
    (scene / "meta_data.json").write_text(json.dumps(meta))
    out = tmp_path / "priors.json"
    assert casa_main(["report", "priors", "--data", str(scene), "--reference-mesh", str(scene / "gt_mesh.ply"),
                      "--output", str(out)]) == 0
    from_mesh = json.loads(out.read_text())
    assert from_mesh["reference"] == "mesh gt_mesh.ply" and from_mesh["images"] == with_sensor.images
    assert from_mesh["pixels"] == pytest.approx(with_sensor.pixels, rel=0.01)
    for key in ("median_m", "p90_m", "rms_m", "low_frequency_share"):
        assert from_mesh[key] == pytest.approx(getattr(with_sensor, key), rel=0.02), key


def test_reference_mesh_refusals(scene, tmp_path, capsys):
    import trimesh

    gt = trimesh.load(scene / "gt_mesh.ply", process=False)
    far = tmp_path / "far.ply"  # a mesh in another frame: no view sees it
    trimesh.Trimesh(gt.vertices + 1000.0, gt.faces, process=False).export(far)
    assert casa_main(["report", "priors", "--data", str(scene), "--reference-mesh", str(far)]) == 2
    assert "is it in the dataset's metric frame?" in capsys.readouterr().err
    cloud = tmp_path / "cloud.ply"
    trimesh.PointCloud(gt.vertices).export(cloud)
    assert casa_main(["report", "priors", "--data", str(scene), "--reference-mesh", str(cloud)]) == 2
    assert "has no faces" in capsys.readouterr().err
    assert casa_main(["report", "priors", "--data", str(scene), "--reference-mesh", str(tmp_path / "none.ply")]) == 2
    assert "does not exist" in capsys.readouterr().err
