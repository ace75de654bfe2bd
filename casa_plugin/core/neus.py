"""NeuS's discrete opacity from SDF samples, with a per-sample sharpness.

Reference formula for the host's ``SDFField.get_alpha`` (nerfstudio 1.1.5, NeuS Eq. 13),
written so that the sharpness may vary per sample (CALADT's s(x, tau)); with a scalar
``inv_s`` it is exactly the host's computation (tested bit for bit).
"""

from __future__ import annotations

from typing import Union

import torch
import torch.nn.functional as F
from torch import Tensor


def neus_alpha(
    sdf: Tensor,
    true_cos: Tensor,
    deltas: Tensor,
    inv_s: Union[Tensor, float],
    cos_anneal_ratio: float = 1.0,
) -> Tensor:
    """Discrete NeuS opacity of each sample.

        iter_cos = -( relu(-cos/2 + 1/2) (1 - r) + relu(-cos) r )          (r: cos-anneal ratio)
        f_next   = f + iter_cos * delta / 2,   f_prev = f - iter_cos * delta / 2
        Phi_s(x) = sigmoid(s x)
        alpha    = clip( (Phi_s(f_prev) - Phi_s(f_next) + 1e-5) / (Phi_s(f_prev) + 1e-5), 0, 1 )

    Args:
        sdf: (..., 1) SDF at the samples.
        true_cos: (..., 1) dot product of ray direction and SDF gradient.
        deltas: (..., 1) sample spacing.
        inv_s: the sharpness s, a scalar (global NeuS inv_s, shape (1,)) or a tensor
            broadcastable to ``sdf`` (per-sample s).
        cos_anneal_ratio: NeuS's annealing of the cosine, r in [0, 1].
    Returns:
        (..., 1) alpha in [0, 1].

    Example: f = 0 at a sample with cos = -1, delta = 0.1, s = 20, r = 1:
    f_prev = 0.05, f_next = -0.05, Phi = (0.731, 0.269), alpha = (0.462 + 1e-5) / (0.731 + 1e-5) = 0.632.
    """
    iter_cos = -(F.relu(-true_cos * 0.5 + 0.5) * (1.0 - cos_anneal_ratio) + F.relu(-true_cos) * cos_anneal_ratio)
    estimated_next_sdf = sdf + iter_cos * deltas * 0.5
    estimated_prev_sdf = sdf - iter_cos * deltas * 0.5
    prev_cdf = torch.sigmoid(estimated_prev_sdf * inv_s)
    next_cdf = torch.sigmoid(estimated_next_sdf * inv_s)
    p = prev_cdf - next_cdf
    c = prev_cdf
    return ((p + 1e-5) / (c + 1e-5)).clip(0.0, 1.0)
