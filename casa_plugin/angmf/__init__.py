"""AngMF (Bae et al., ICCV 2021): surface normals with an Angular von Mises-Fisher
concentration kappa per pixel, the source of CASA-SDF's semantic uncertainty U_sem.

A clean-room PyTorch implementation that loads the official ``scannet.pt`` / ``nyu.pt``
checkpoints strictly (see :mod:`casa_plugin.angmf.model`). No weights are shipped or
downloaded: the encoder is built with timm (``pretrained=False``) and every parameter comes
from the checkpoint.

Public API: :class:`AngMF`, :func:`load_angmf`, :func:`predict_normal_kappa`,
:class:`AngMFCheckpointError`, :func:`expected_angular_error`.

Importing this package is cheap; timm is imported when a model is built.
"""

from .model import (
    AngMF,
    AngMFCheckpointError,
    expected_angular_error,
    load_angmf,
    predict_normal_kappa,
)

__all__ = ["AngMF", "AngMFCheckpointError", "expected_angular_error", "load_angmf", "predict_normal_kappa"]
