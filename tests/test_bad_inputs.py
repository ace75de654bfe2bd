"""Bad inputs are refused with ONE clear line; broken runs never look like success.

One table per kind of guarantee. Each row: the input (a change to a copy of the `tiny` scene, or
a flag), the command, the expected exit status and the words the message must contain.
Exit status 2 = refused input (casa's CLI convention), 3 = training stopped on a non-finite value.
"""

from __future__ import annotations

import shutil
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, List

import numpy as np
import pytest

from bad_input_helpers import (FAST_TRAIN, assert_one_clear_line, edit_meta, frame_file, nan_entry, pairs, pairs_file,
                               run_casa, set_c2w, train_argv)


# the commands that read a dataset: each goes through the shared validator
def via_precompute(data: Path, tmp: Path) -> list:
    return ["precompute", "--data", data]


def via_eval(data: Path, tmp: Path) -> list:
    return ["eval", "--mesh", data / "gt_mesh.ply", "--gt", data / "gt_mesh.ply", "--data", data,
            "--protocol", "scannet", "--cull", "frustum", "--output", tmp / "eval.json"]


def via_train(data: Path, tmp: Path) -> list:
    return train_argv(data, tmp / "out", "--max-num-iterations", "1")


READERS = {"precompute": via_precompute, "eval": via_eval, "train": via_train}



# ----------------------------------------------------------------------------- 1. datasets

def _set_k(i, fn):
    def change(meta):
        k = np.asarray(meta["frames"][i]["intrinsics"], dtype=np.float64)
        fn(k)
        meta["frames"][i]["intrinsics"] = k.tolist()
    return lambda data: edit_meta(data, change)



def _scaled_rotation(m):
    m[:3, :3] *= 1.01
    return m


def _reflection(m):
    m[:3, 0] *= -1
    return m


def _half_size_image(data: Path) -> None:
    import cv2

    path = frame_file(data, 4, "rgb_path")
    img = cv2.imread(str(path))
    cv2.imwrite(str(path), cv2.resize(img, (32, 24)))


def _truncate(i, key):
    def change(data: Path):
        path = frame_file(data, i, key)
        path.write_bytes(path.read_bytes()[:200])
    return change


def _int_depth(data: Path) -> None:
    path = frame_file(data, 2, "mono_depth_path")
    np.save(path, (np.load(path) * 1000).astype(np.int32))


def _normals_in_minus_one_one(data: Path) -> None:
    path = frame_file(data, 5, "mono_normal_path")
    np.save(path, np.load(path) * 2.0 - 1.0)


def _png_sensor_depth(data: Path) -> None:
    import cv2

    path = frame_file(data, 0, "sensor_depth_path")
    png = path.with_suffix(".png")
    cv2.imwrite(str(png), (np.load(path) * 1000).astype(np.uint16))
    edit_meta(data, lambda meta: meta["frames"][0].__setitem__("sensor_depth_path", png.name))


def _external(value_of):
    def change(data: Path):
        edit_meta(data, lambda meta: meta["frames"][1].__setitem__("rgb_path", value_of(data, meta)))
    return change




def _replace_image(i: int, write: Callable[[np.ndarray, Path], Path]):
    """Frame i's image rewritten by ``write(rgb uint8 (H,W,3), stem path) -> new file`` and renamed in meta."""
    def change(data: Path):
        import cv2

        old = frame_file(data, i, "rgb_path")
        rgb = cv2.cvtColor(cv2.imread(str(old), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        new = write(rgb, old.with_suffix(""))
        edit_meta(data, lambda m: m["frames"][i].update(rgb_path=new.name))
    return change


def _exif_jpeg(orientation: int):
    def write(rgb: np.ndarray, stem: Path) -> Path:
        from PIL import Image

        img = Image.fromarray(rgb)
        exif = img.getexif()
        exif[0x0112] = orientation
        path = stem.with_suffix(".jpg")
        img.save(path, exif=exif, quality=95)
        return path
    return write


def _rgba_png(alpha_min: int):
    def write(rgb: np.ndarray, stem: Path) -> Path:
        from PIL import Image

        alpha = np.full(rgb.shape[:2], 255, np.uint8)
        alpha[0, 0] = alpha_min
        path = stem.with_name(stem.name + "_rgba.png")
        Image.fromarray(np.dstack([rgb, alpha]), mode="RGBA").save(path)
        return path
    return write


def _gray16_png(rgb: np.ndarray, stem: Path) -> Path:
    import cv2

    path = stem.with_name(stem.name + "_gray16.png")
    gray = (rgb.mean(axis=2) / 255.0 * 65535.0).astype(np.uint16)
    cv2.imwrite(str(path), gray)
    return path


def _truncated_png(i: int):
    def change(data: Path):
        path = frame_file(data, i, "rgb_path")
        path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    return change


def _link_outside(i: int, what: str):
    """Frame i's image (what='file') or the folder holding it (what='folder') moved outside the dataset and
    reached through a symbolic link inside it."""
    def change(data: Path):
        outside = data.parent / "elsewhere"
        outside.mkdir(exist_ok=True)
        src = frame_file(data, i, "rgb_path")
        if what == "file":
            moved = outside / src.name
            src.rename(moved)
            src.symlink_to(moved)
        else:
            (outside / "imgs").mkdir(exist_ok=True)
            src.rename(outside / "imgs" / src.name)
            (data / "imgs").symlink_to(outside / "imgs")
            edit_meta(data, lambda m: m["frames"][i].update(rgb_path=f"imgs/{src.name}"))
    return change


def _worldtogt(value):
    return lambda d: edit_meta(d, lambda m: m.update(worldtogt=value))


def _far_camera(m):
    m[0, 3] = 1e12
    return m


def _zero_length_normals(data: Path) -> None:
    path = frame_file(data, 3, "mono_normal_path")
    np.save(path, np.full_like(np.load(path), 0.5))  # (n + 1) / 2 of n = 0


def _sensor_depth(fill: float, frames=(0,)):
    def change(data: Path):
        for i in frames:
            path = frame_file(data, i, "sensor_depth_path")
            np.save(path, np.full_like(np.load(path), fill))
    return change


def _all_sensor_depth(fill: float):
    def change(data: Path):
        import json

        n = len(json.loads((data / "meta_data.json").read_text())["frames"])
        _sensor_depth(fill, range(n))(data)
    return change


@dataclass
class Case:
    id: str
    setup: Callable[[Path], None]
    code: int
    words: List[str]
    readers: List[str] = field(default_factory=lambda: list(READERS))


DATASET_CASES = [
    # cameras (every reader: the dataparser through casa train, precompute, eval)
    Case("nan-camtoworld", set_c2w(3, nan_entry), 2, ["frames[3].camtoworld", "NaN"]),
    Case("non-orthonormal-rotation", set_c2w(2, _scaled_rotation), 2, ["frames[2].camtoworld", "not orthonormal"]),
    Case("reflection", set_c2w(6, _reflection), 2, ["frames[6].camtoworld", "det -1.000", "reflection"]),
    Case("camtoworld-2x4", set_c2w(1, lambda m: m[:2]), 2, ["frames[1].camtoworld", "shape (2, 4)"]),
    Case("fx-zero", _set_k(1, lambda k: k.__setitem__((0, 0), 0.0)), 2, ["frames[1].intrinsics", "fx = 0"]),
    Case("nan-intrinsics", _set_k(7, lambda k: k.__setitem__((1, 1), np.nan)), 2, ["frames[7].intrinsics", "NaN"]),
    Case("principal-point-outside", _set_k(0, lambda k: k.__setitem__((0, 2), 640.0)), 2,
         ["frames[0].intrinsics", "principal point", "outside the 64x48 image"]),
    Case("skewed-intrinsics", _set_k(0, lambda k: k.__setitem__((0, 1), 30.0)), 2,
         ["frames[0].intrinsics", "K[0][1] (skew) = 30", "no skew"]),
    Case("camera-1e12-away", set_c2w(2, _far_camera), 2,
         ["frames[2].camtoworld", "from the scene box's centre", "half-diagonal", "casa convert"]),
    Case("half-size-image", _half_size_image, 2, ["frames[4].rgb_path", "000004_rgb.png is 32x24", "64x48"]),
    Case("image-side-over-16k", lambda d: edit_meta(d, lambda m: m.update(height=20000)), 2,
         ["'height' = 20000", "16384"]),
    Case("camera-model-fisheye", lambda d: edit_meta(d, lambda m: m.update(camera_model="OPENCV_FISHEYE")), 2,
         ["camera_model 'OPENCV_FISHEYE' unsupported", "undistort"]),
    Case("fov-of-fx-1e-12", _set_k(2, lambda k: k.__setitem__((0, 0), 1e-12)), 2,
         ["frames[2].intrinsics", "fx = 1e-12", "field of view", "1-179 deg"]),
    Case("singular-worldtogt", _worldtogt([[0, 0, 0, 1], [0, 0, 0, 2], [0, 0, 0, 3], [0, 0, 0, 1]]), 2,
         ["worldtogt", "det 0", "similarity"]),
    Case("skewed-worldtogt", _worldtogt([[2, 1, 0, 0], [0, 2, 0, 0], [0, 0, 2, 0], [0, 0, 0, 1]]), 2,
         ["worldtogt is not a similarity transform"]),
    Case("scene-box-radius-nan", lambda d: edit_meta(d, lambda m: m["scene_box"].update(radius=float("nan"))), 2,
         ["scene_box.radius = nan", "finite number"]),
    Case("frames-as-dict", lambda d: edit_meta(d, lambda m: m.update(frames={"0": m["frames"][0]})), 2,
         ["'frames' must be a list of frame objects, got a JSON object"]),
    # images: the one reader's rules, the same for every reader
    Case("rgb-path-is-a-directory", lambda d: edit_meta(d, lambda m: m["frames"][3].update(rgb_path=".")), 2,
         ["frames[3].rgb_path", "is a directory"]),
    Case("two-frames-one-image", lambda d: edit_meta(d, lambda m: m["frames"][4].update(
        rgb_path=m["frames"][3]["rgb_path"])), 2, ["frames[4].rgb_path", "also frames[3].rgb_path"]),
    Case("exif-orientation-3", _replace_image(2, _exif_jpeg(3)), 2, ["frames[2].rgb_path", "EXIF Orientation is 3"]),
    Case("exif-orientation-6", _replace_image(2, _exif_jpeg(6)), 2, ["frames[2].rgb_path", "EXIF Orientation is 6"]),
    Case("rgba-with-transparent-pixels", _replace_image(9, _rgba_png(0)), 2,
         ["frames[9].rgb_path", "1 transparent pixels"]),
    Case("truncated-png", _truncated_png(5), 2, ["frames[5].rgb_path", "000005_rgb.png", "truncated"]),
    # priors
    Case("truncated-depth-npy", _truncate(2, "mono_depth_path"), 2, ["frames[2].mono_depth_path", "truncated"]),
    Case("int-depth-npy", _int_depth, 2, ["frames[2].mono_depth_path", "dtype int32", "float"]),
    Case("normals-in-minus-one-one", _normals_in_minus_one_one, 2,
         ["frames[5].mono_normal_path", "[-1, 1]", "(array + 1) / 2"], readers=["train"]),
    Case("zero-length-normals", _zero_length_normals, 2,
         ["frames[3].mono_normal_path", "shorter than 0.5", "zero vector"], readers=["train"]),
    Case("negative-sensor-depth", _sensor_depth(-1.0), 2,
         ["frames[0].sensor_depth_path", "negative value", "0 = no reading"], readers=["train"]),
    Case("sensor-depth-without-a-valid-pixel", _all_sensor_depth(0.0), 2,
         ["sensor depth of all", "no valid pixel", "frustums alone"], readers=["train"]),
    Case("png-sensor-depth", _png_sensor_depth, 2,
         ["frames[0].sensor_depth_path", "unsupported", "convert", "000000_sensor_depth.npy"]),
    # paths
    Case("absolute-rgb-path", _external(lambda d, m: str((d / m["frames"][1]["rgb_path"]).absolute())), 2,
         ["frames[1].rgb_path", "outside the dataset root", "--allow-external-paths"]),
    Case("dotdot-rgb-path", _external(lambda d, m: f"../outside/{m['frames'][1]['rgb_path']}"), 2,
         ["frames[1].rgb_path", "outside the dataset root", "--allow-external-paths"]),
    Case("symlinked-file-outside", _link_outside(1, "file"), 2,
         ["frames[1].rgb_path", "is a link to", "outside the dataset root", "--allow-external-paths"]),
    Case("symlinked-folder-outside", _link_outside(1, "folder"), 2,
         ["frames[1].rgb_path = 'imgs/000001_rgb.png'", "is a link to", "--allow-external-paths"]),
    # pairs
    Case("pairs-true", pairs(True), 2, ["pairs must be null, a file name"], readers=["precompute", "train"]),
    Case("pairs-negative", pairs([[-1, 2]]), 2, ["pairs[0]", "source -1 is out of range"],
         readers=["precompute", "train"]),
    Case("pairs-out-of-range", pairs([[1], [10]]), 2, ["pairs[1]", "source 10 is out of range"],
         readers=["precompute", "train"]),
    Case("pairs-row-for-missing-view", pairs_file("0 1 2\n12 3 4\n"), 2,
         ["pairs.txt: line 2", "reference '12' is not a frame"], readers=["precompute", "train"]),
    Case("pairs-duplicate-row", pairs_file("0 1 2\n3 4\n0 5\n"), 2,
         ["pairs.txt: line 3", "a second row for frame 0"], readers=["precompute", "train"]),
    Case("pairs-self-source", pairs_file("2 2 3\n"), 2, ["frame 2 lists itself"], readers=["precompute", "train"]),
]


@pytest.mark.parametrize("case,reader", [(c, r) for c in DATASET_CASES for r in c.readers],
                         ids=[f"{c.id}-{r}" for c in DATASET_CASES for r in c.readers])
def test_bad_dataset_is_refused_with_one_line(case: Case, reader: str, scene, tmp_path, capsys):
    case.setup(scene)
    code, out, err = run_casa(READERS[reader](scene, tmp_path), capsys)
    assert_one_clear_line(code, err, case.code, case.words)
    if reader == "train":  # refused before nerfstudio prints (and saves) its config
        assert "max_num_iterations" not in out and not (tmp_path / "out").exists()


@pytest.mark.slow
def test_ns_train_refuses_a_bad_dataset_with_one_line(scene, tmp_path, capsys):
    """ns-train itself (no casa train pre-check): the trainer's setup prints the dataparser's error."""
    from nerfstudio.scripts.train import main as ns_train_main

    from casa_plugin.experiments.stages import build_config, trainer_argv

    set_c2w(3, nan_entry)(scene)
    config = build_config("casa-monosdf", trainer_argv("casa-monosdf", "cpu", scene, tmp_path / "out", None, "run",
                                                       FAST_TRAIN + ["--max-num-iterations", "1"]))
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        ns_train_main(config)
    assert_one_clear_line(exit_.value.code, capsys.readouterr().err, 2, ["frames[3].camtoworld", "NaN"])


def test_bad_prior_through_the_dataparser_names_the_frame(scene):
    """The dataset class (ns-train's path) uses the same checks when it loads an array."""
    from casa_plugin.dataset.validate import DataFormatError
    from casa_plugin.ns.data import CasaDataParserConfig, CasaSDFDataset

    dataset = CasaSDFDataset(CasaDataParserConfig(data=scene).setup().get_dataparser_outputs("train"))
    _normals_in_minus_one_one(scene)
    with pytest.raises(DataFormatError, match=r"frames\[5\]\.mono_normal_path: .*\[-1, 1\]"):
        dataset[5]
    _truncate(3, "mono_depth_path")(scene)
    with pytest.raises(DataFormatError, match=r"frames\[3\]\.mono_depth_path: .*truncated"):
        dataset[3]


# ----------------------------------------------------------------------------- 2. accepted forms
def _sdfstudio_pairs(data: Path) -> None:
    # sdfstudio's pairs.txt: image names, reference first, sources by ASCENDING similarity (best last)
    (data / "pairs.txt").write_text("000000.png 000007.png 000003.png 000005.png\n000001.png 000002.png\n")


ACCEPTED = [
    # (id, change, check(meta, pairs, stderr))
    ("camtoworld-3x4", set_c2w(1, lambda m: m[:3]),
     lambda meta, pairs, err: np.asarray(meta["frames"][1]["camtoworld"]).shape == (4, 4)),
    ("camera-model-open-cv", lambda d: edit_meta(d, lambda m: m.update(camera_model="OPEN_CV")),
     lambda meta, pairs, err: meta["camera_model"] == "OPENCV"),
    ("sdfstudio-pairs-names", _sdfstudio_pairs,
     lambda meta, pairs, err: pairs[0] == [5, 3, 7] and pairs[1] == [2] and pairs[2] == []),
    ("pairs-null", pairs(None), lambda meta, pairs, err: pairs is None),
    ("pairs-inline-ints", pairs([[1, 2], [0]]), lambda meta, pairs, err: pairs[:3] == [[1, 2], [0], []]),
    ("pairs-inline-strings", pairs(["1 2", "0 3"]), lambda meta, pairs, err: pairs[:2] == [[1, 2], [0, 3]]),
    ("casa-index-pairs-best-first", pairs_file("000000 000004 000002\n"),
     lambda meta, pairs, err: pairs[0] == [4, 2]),
    ("symlink-inside-the-dataset", lambda d: (frame_file(d, 1, "rgb_path").rename(d / "moved.png"),
                                              frame_file(d, 1, "rgb_path").symlink_to(d / "moved.png")),
     lambda meta, pairs, err: meta["external_paths"] == []),
    ("unknown-keys-listed-once",
     lambda d: edit_meta(d, lambda m: (m.update(my_extra=1), m["frames"][0].update(exposure=3))),
     lambda meta, pairs, err: err.count("ignoring unknown keys") == 1 and "my_extra" in err and "exposure (in 1)" in err),
]


def test_one_image_reader_for_training_and_precompute(scene):
    """A 16-bit grayscale PNG (scaled by 65535, replicated to RGB) and a fully opaque RGBA PNG (alpha dropped):
    the dataset class (training) and casa precompute's loader see the same pixels, the declared ones."""
    import cv2

    from casa_plugin.dataset.images import read_image
    from casa_plugin.ns.data import CasaDataParserConfig, CasaSDFDataset
    from casa_plugin.saua.inputs import load_rgb

    _replace_image(2, _gray16_png)(scene)
    _replace_image(9, _rgba_png(255))(scene)
    dataset = CasaSDFDataset(CasaDataParserConfig(data=scene).setup().get_dataparser_outputs("train"))
    gray = cv2.imread(str(frame_file(scene, 2, "rgb_path")), cv2.IMREAD_UNCHANGED)
    assert gray.dtype == np.uint16 and gray.ndim == 2
    expected = np.repeat((gray / 65535.0).astype(np.float32)[..., None], 3, axis=2)
    index = {Path(p).name: i for i, p in enumerate(dataset._dataparser_outputs.image_filenames)}
    for frame, want in ((2, expected), (9, None)):
        path = frame_file(scene, frame, "rgb_path")
        trained = dataset.get_image_float32(index[path.name]).numpy()
        precomputed = load_rgb(path, trained.shape[:2])
        assert np.array_equal(trained, precomputed) and trained.shape[-1] == 3
        if want is not None:
            np.testing.assert_allclose(trained, want, atol=1e-7)
            # 16 bits kept (values off the 8-bit grid), not cut to the low or high byte
            assert np.abs(trained * 255 - np.round(trained * 255)).max() > 1e-3
    np.testing.assert_array_equal(read_image(frame_file(scene, 9, "rgb_path")),
                                  dataset.get_image_float32(index[frame_file(scene, 9, "rgb_path").name]).numpy())


@pytest.mark.parametrize("case", ACCEPTED, ids=[c[0] for c in ACCEPTED])
def test_accepted_forms(case, scene, capsys):
    from casa_plugin.dataset import validate

    _, change, check = case
    change(scene)
    validate._already_noted.clear()
    capsys.readouterr()
    meta = validate.read_meta(scene)
    validate.read_meta(scene)  # read twice: notes appear once
    from casa_plugin.dataset.pairs import read_pairs

    pairs = read_pairs(scene, meta)
    assert check(meta, pairs, capsys.readouterr().err)


def test_external_paths_opt_in_is_recorded(scene, tmp_path, capsys):
    from casa_plugin.dataset import validate

    elsewhere = tmp_path / "elsewhere.png"
    shutil.copy(frame_file(scene, 1, "rgb_path"), elsewhere)
    edit_meta(scene, lambda meta: meta["frames"][1].__setitem__("rgb_path", str(elsewhere)))
    with pytest.raises(validate.DataFormatError, match="--allow-external-paths"):
        validate.read_meta(scene)
    meta = validate.read_meta(scene, allow_external_paths=True)
    assert meta["external_paths"] == [f"frames[1].rgb_path = {elsewhere}"]
    from casa_plugin.ns.data import CasaDataParserConfig

    outputs = CasaDataParserConfig(data=scene, allow_external_paths=True).setup().get_dataparser_outputs("train")
    assert outputs.image_filenames[1] == elsewhere and outputs.metadata["external_paths"]


@pytest.mark.parametrize("fill,words", [(-1.0, ["sensor depth has", "negative value", "0 = no reading"]),
                                        (0.0, ["no valid pixel", "would be frustum culling", "--cull frustum"])],
                         ids=["negative", "no-valid-pixel"])
def test_frustum_depth_culling_refuses_sensor_depth_it_cannot_use(fill, words, scene, tmp_path, capsys):
    """Sensor depth that is all negative or all 0 would silently make frustum-depth culling plain frustum culling."""
    _all_sensor_depth(fill)(scene)
    code, _, err = run_casa(["eval", "--mesh", scene / "gt_mesh.ply", "--gt", scene / "gt_mesh.ply", "--data", scene,
                             "--protocol", "scannet", "--cull", "frustum-depth", "--output", tmp_path / "eval.json"],
                            capsys)
    assert_one_clear_line(code, err, 2, words)
    assert not (tmp_path / "eval.json").exists()
