"""The one image reader: every RGB image of a dataset is read by :func:`read_image`, and checked by
:func:`check_image` when the dataset is validated, so training, ``casa precompute`` and every other
reader see the same pixels.

What is read, and how (a declared choice for each case):

* **Channels.** RGB is used as it is; grayscale is replicated to three channels; an alpha channel is
  dropped when the image is fully opaque, and an image with transparent pixels is refused (a dataset
  has no use for alpha: flatten it onto a background, or give the frame a ``foreground_mask``);
  palette images are expanded to RGB. Other modes (CMYK, float) are refused.
* **Bit depth.** 8-bit values are divided by 255, 16-bit ones by 65535: a 16-bit PNG keeps its range.
* **EXIF orientation.** Pixels are read as stored. An image whose EXIF Orientation is not 1 (the
  camera wrote it rotated or mirrored and asks viewers to turn it) is refused: its intrinsics would be
  those of one layout and its pixels of another. Re-save it upright and rotate its intrinsics.
* **Formats.** PNG, JPEG, TIFF, BMP, WebP, PPM/PGM and JPEG 2000 (what both Pillow's header reader and
  OpenCV's decoder read). Any other format Pillow recognises (GIF, TGA, ICO, PCX, ...) is refused as not
  supported, naming the formats that are and how to convert the file, not as a corrupt file.
* **Integrity.** A truncated or corrupt file is refused when the dataset is validated (PNG chunk
  checksums, a JPEG's end marker) and again at decode time, with one line naming the file.

numpy, Pillow and OpenCV only (no torch).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Tuple

import numpy as np

#: EXIF tag of the orientation
EXIF_ORIENTATION = 0x0112
#: Pillow modes read here -> what they become
MODES = {"RGB": "RGB", "RGBA": "RGB (opaque alpha dropped)", "L": "grayscale x3", "LA": "grayscale x3",
         "P": "palette -> RGB", "PA": "palette -> RGB", "I;16": "16-bit grayscale x3", "I;16B": "16-bit grayscale x3",
         "I;16L": "16-bit grayscale x3", "I": "16-bit grayscale x3", "1": "binary x3"}


#: Pillow's names of the file formats read here (OpenCV decodes them) -> how messages name them
FORMATS = {"PNG": "PNG", "JPEG": "JPEG", "TIFF": "TIFF", "BMP": "BMP", "WEBP": "WebP", "PPM": "PPM/PGM",
           "JPEG2000": "JPEG 2000"}

#: modes with an alpha channel (read_image refuses transparent pixels)
ALPHA_MODES = {"RGBA", "LA", "PA"}


class ImageError(ValueError):
    """An image that cannot be used as it is; the message (one line) names the file, what is wrong and the fix."""


@dataclass(frozen=True)
class ImageInfo:
    width: int
    height: int
    mode: str
    format: str


def image_info(path: Path, where: str = "") -> ImageInfo:
    """Size, mode and format of an image from its header, with the orientation and mode rules applied (module
    docstring). Raises ImageError."""
    from PIL import Image

    at = f"{where}: " if where else ""
    path = Path(path)
    if path.is_dir():
        raise ImageError(f"{at}{path} is a directory, not an image file; point the path at the image")
    try:
        with Image.open(path) as img:
            info = ImageInfo(int(img.size[0]), int(img.size[1]), img.mode, img.format or "?")
            orientation = img.getexif().get(EXIF_ORIENTATION, 1)
    except FileNotFoundError:
        raise ImageError(f"{at}{path} does not exist") from None
    except Exception as err:  # noqa: BLE001 - any decoder failure is the user's file
        raise ImageError(f"{at}{path}: not a readable image ({type(err).__name__}: {err})") from None
    if info.format not in FORMATS:
        target = path.with_suffix(".png").name
        raise ImageError(f"{at}{path}: {info.format} images are not supported (casa reads "
                         f"{', '.join(FORMATS.values())}); convert it, e.g. `python -c \"from PIL import Image; "
                         f"Image.open('{path.name}').convert('RGB').save('{target}')\"`, and point the path at "
                         f"{target}")
    if orientation not in (1, None):
        raise ImageError(f"{at}{path}: EXIF Orientation is {orientation} (the pixels are stored rotated or mirrored); "
                         "casa reads pixels as stored, so the intrinsics would not match them: re-save the image "
                         "upright (e.g. PIL.ImageOps.exif_transpose) and rotate its intrinsics, or remove the tag if "
                         "the intrinsics already describe the stored pixels")
    if info.mode not in MODES:
        raise ImageError(f"{at}{path}: image mode {info.mode} ({info.format}) is not read; save it as an 8- or 16-bit "
                         "RGB or grayscale PNG/JPEG")
    return info


def check_image(path: Path, width: int, height: int, where: str = "") -> ImageInfo:
    """:func:`image_info`, the size against ``width`` x ``height``, and the file's integrity (PNG chunk checksums,
    JPEG end marker), without decoding the pixels."""
    from PIL import Image

    at = f"{where}: " if where else ""
    info = image_info(path, where)
    if (info.width, info.height) != (width, height):
        raise ImageError(f"{at}{path} is {info.width}x{info.height}, meta_data.json says {width}x{height} (width x "
                         "height); resize the image (and scale its intrinsics), or fix height/width")
    try:
        with Image.open(path) as img:
            img.verify()
    except Exception as err:  # noqa: BLE001
        raise ImageError(f"{at}{path}: the file is truncated or corrupt ({type(err).__name__}: {err}); restore or "
                         "re-export it") from None
    if info.format == "JPEG":
        with open(path, "rb") as f:
            f.seek(-2, 2)
            if f.read(2) != b"\xff\xd9":
                raise ImageError(f"{at}{path}: the JPEG has no end marker (the file was cut short); restore or "
                                 "re-export it")
    if info.mode in ALPHA_MODES:  # transparency needs the pixels: decode these (rare) images once here
        read_image(path, where, shape=(height, width))
    return info


def read_image(path: Path, where: str = "", shape: Tuple[int, int] = None) -> np.ndarray:
    """(H, W, 3) float32 RGB in [0, 1] by the rules of the module docstring; ``shape`` (H, W) is checked when
    given. Raises ImageError."""
    import cv2

    at = f"{where}: " if where else ""
    image_info(path, where)
    raw = cv2.imread(str(path), cv2.IMREAD_UNCHANGED | cv2.IMREAD_IGNORE_ORIENTATION)
    if raw is None:
        raise ImageError(f"{at}{path}: the image cannot be decoded (truncated or corrupt); restore or re-export it")
    if raw.dtype == np.uint8:
        scale = 255.0
    elif raw.dtype == np.uint16:
        scale = 65535.0
    else:
        raise ImageError(f"{at}{path}: {raw.dtype} pixels are not read; save 8- or 16-bit images")
    if raw.ndim == 2:
        rgb = np.repeat(raw[..., None], 3, axis=2)
    elif raw.shape[2] == 4:
        alpha = raw[..., 3]
        transparent = int(np.count_nonzero(alpha < scale))
        if transparent:
            raise ImageError(f"{at}{path}: {transparent} transparent pixels (alpha < max): a dataset has no use for "
                             "alpha; flatten the image onto a background, or give the frame a foreground_mask")
        rgb = cv2.cvtColor(raw, cv2.COLOR_BGRA2RGB)
    elif raw.shape[2] == 3:
        rgb = cv2.cvtColor(raw, cv2.COLOR_BGR2RGB)
    elif raw.shape[2] == 2:  # grayscale + alpha
        if int(np.count_nonzero(raw[..., 1] < scale)):
            raise ImageError(f"{at}{path}: transparent pixels (alpha < max): flatten the image onto a background")
        rgb = np.repeat(raw[..., :1], 3, axis=2)
    else:
        raise ImageError(f"{at}{path}: {raw.shape[2]} channels are not read")
    if shape is not None and rgb.shape[:2] != tuple(shape):
        raise ImageError(f"{at}{path} is {rgb.shape[1]}x{rgb.shape[0]}, expected {shape[1]}x{shape[0]} (width x "
                         "height)")
    return (rgb.astype(np.float32) / scale).astype(np.float32)


__all__ = ["ImageError", "ImageInfo", "check_image", "image_info", "read_image"]
