"""Per-ray monocular prior losses (MonoSDF baseline and the CASA-SDF paper's forms).

Pure functions on tensors; nothing here knows about nerfstudio. Every loss returns a
PER-RAY value of shape (R,), so that a caller can weight rays individually (SAUA's
w_prior(r, tau)) before reducing with a mean. With unit weights, ``loss.mean()`` is the
batch loss of the corresponding reference implementation.

Notation: R rays, rendered normal N(r) and depth D(r); monocular priors n_hat(r), D_hat(r).
"""

from __future__ import annotations

from typing import Tuple

import torch
from torch import Tensor

# --------------------------------------------------------------------------- normals


def normal_loss_l1_cos(normal_pred: Tensor, normal_prior: Tensor) -> Tensor:
    """MonoSDF / nerfstudio normal loss, per ray (Eq. 14 of MonoSDF).

    L(r) = || N(r) - n_hat(r) ||_1 + (1 - N(r) . n_hat(r)), both normalised first.
    ``normal_loss_l1_cos(N, n).mean()`` equals nerfstudio's ``monosdf_normal_loss(N, n)``.

    Args:
        normal_pred: (R, 3) rendered normals (any length).
        normal_prior: (R, 3) prior normals, same frame.
    Returns:
        (R,) per-ray loss.

    Example: N = (0,0,1), n_hat = (0,1,0) -> l1 = 2, cos term = 1, L = 3.
    """
    n_pred = torch.nn.functional.normalize(normal_pred, p=2, dim=-1)
    n_prior = torch.nn.functional.normalize(normal_prior, p=2, dim=-1)
    l1 = torch.abs(n_pred - n_prior).sum(dim=-1)
    cos = 1.0 - torch.sum(n_pred * n_prior, dim=-1)
    return l1 + cos


def normal_loss_cosine(normal_pred: Tensor, normal_prior: Tensor) -> Tensor:
    """The CASA-SDF paper's normal loss, per ray: L_normal(r) = | 1 - n_hat(r)^T N(r) |.

    Both vectors are normalised first (the paper's n_hat and N are unit normals).

    Args:
        normal_pred: (R, 3) rendered normals.
        normal_prior: (R, 3) prior normals, same frame.
    Returns:
        (R,) per-ray loss in [0, 2].

    Example: N = (0,0,1), n_hat = (0,0.6,0.8) -> L = 1 - 0.8 = 0.2.
    """
    n_pred = torch.nn.functional.normalize(normal_pred, p=2, dim=-1)
    n_prior = torch.nn.functional.normalize(normal_prior, p=2, dim=-1)
    return torch.abs(1.0 - torch.sum(n_pred * n_prior, dim=-1))


# --------------------------------------------------------------------------- depth


def _group_ids(image_ids: Tensor) -> Tuple[Tensor, int]:
    """Map arbitrary image indices (R,) to contiguous group ids 0..G-1, numbered in increasing image index (as
    ``torch.unique``'s inverse), and R: a bound on G that needs no host sync (the per-group buffers get R entries;
    those past G stay empty and are never gathered).

    Example: image_ids [7, 3, 7, 9] -> groups [1, 0, 1, 2], bound 4."""
    ids = image_ids.reshape(-1)
    sorted_ids, order = torch.sort(ids, stable=True)
    starts_group = torch.zeros_like(sorted_ids, dtype=torch.long)
    starts_group[1:] = (sorted_ids[1:] != sorted_ids[:-1]).long()
    groups = torch.empty_like(starts_group).scatter_(0, order, torch.cumsum(starts_group, 0))
    return groups, int(ids.numel())


def per_image_scale_shift(pred: Tensor, target: Tensor, image_ids: Tensor) -> Tuple[Tensor, Tensor]:
    """Closed-form least-squares scale s_i and shift t_i per image i (MiDaS / MonoSDF).

    (s_i, t_i) = argmin_{s,t} sum_{r in i} (s * pred(r) + t - target(r))^2, solved from the
    2x2 normal equations; a degenerate image (all pred equal, e.g. a single ray) gets
    s = 0, t = mean(target) — the loss of such an image is then its target variance,
    which is 0 for one ray.

    Args:
        pred: (R,) values to align (rendered depth; gradients flow through s and t as in
            MonoSDF, which solves the fit with the rendered depth attached to the graph).
        target: (R,) reference values (the affine-invariant prior).
        image_ids: (R,) int image index of each ray.
    Returns:
        scale (R,), shift (R,): each ray's image's s_i and t_i.
    """
    groups, num_groups = _group_ids(image_ids)
    zeros = pred.new_zeros(num_groups)
    a00 = zeros.index_add(0, groups, pred * pred)
    a01 = zeros.index_add(0, groups, pred)
    a11 = zeros.index_add(0, groups, torch.ones_like(pred))
    b0 = zeros.index_add(0, groups, pred * target)
    b1 = zeros.index_add(0, groups, target)
    det = a00 * a11 - a01 * a01
    valid = det.abs() > 1e-12
    safe_det = torch.where(valid, det, torch.ones_like(det))
    scale = torch.where(valid, (a11 * b0 - a01 * b1) / safe_det, torch.zeros_like(det))
    shift = torch.where(valid, (-a01 * b0 + a00 * b1) / safe_det, b1 / a11.clamp_min(1.0))
    return scale[groups], shift[groups]


def depth_loss_scale_shift(
    depth_pred: Tensor,
    depth_prior: Tensor,
    image_ids: Tensor,
    prior_scale: float = 50.0,
    prior_shift: float = 0.5,
) -> Tensor:
    """MonoSDF's scale-and-shift-invariant depth loss, per ray, for any rays per batch.

    target(r) = prior_scale * D_hat(r) + prior_shift   (MonoSDF's ``depth*50 + 0.5``),
    (s_i, t_i) = per-image least squares of the rendered depth onto the target,
    L(r) = 0.5 * (s_i D(r) + t_i - target(r))^2.

    The factor 0.5 reproduces MonoSDF's reduction (sum of squares / (2 M)), so the mean
    over the rays of one image equals MonoSDF's data term for that image. The fit is only
    meaningful over rays of ONE image: use the single-image pixel sampler (default).

    Args:
        depth_pred: (R,) rendered z-depth.
        depth_prior: (R,) monocular (affine-invariant) depth.
        image_ids: (R,) image index of each ray.
    Returns:
        (R,) per-ray loss.
    """
    target = depth_prior * prior_scale + prior_shift
    scale, shift = per_image_scale_shift(depth_pred, target, image_ids)
    return 0.5 * (scale * depth_pred + shift - target) ** 2


def group_median(values: Tensor, groups: Tensor, num_groups: int) -> Tensor:
    """Lower median of ``values`` (R,) within each group 0..G-1 (as ``torch.median``)."""
    by_value = torch.argsort(values, stable=True)
    by_group = by_value[torch.argsort(groups[by_value], stable=True)]
    counts = torch.bincount(groups, minlength=num_groups)
    starts = torch.cumsum(counts, 0) - counts
    return values[by_group][starts + (counts - 1) // 2]


def per_image_median_scale(reference: Tensor, prior: Tensor, image_ids: Tensor) -> Tensor:
    """Median scaling s_i = median_{r in i} reference(r) / median_{r in i} prior(r).

    Args:
        reference: (R,) metric-scale values (rendered depth, detached by the caller).
        prior: (R,) prior values to bring to that scale.
        image_ids: (R,) image index of each ray.
    Returns:
        (R,) each ray's image's scale. Non-positive prior medians give scale 0 (the
        caller's loss is then |D|, i.e. the prior is effectively ignored, never NaN).
    """
    groups, num_groups = _group_ids(image_ids)
    med_ref = group_median(reference, groups, num_groups)
    med_prior = group_median(prior, groups, num_groups)
    positive = med_prior > 0
    scale = torch.where(positive, med_ref / torch.where(positive, med_prior, torch.ones_like(med_prior)), 0.0)
    return scale[groups]


def depth_loss_median_l1(depth_pred: Tensor, depth_prior: Tensor, image_ids: Tensor) -> Tensor:
    """The CASA-SDF paper's depth loss, per ray: L_depth(r) = | s_i D_hat(r) - D(r) |.

    D_hat is "aligned to the metric scale via median scaling": s_i is the ratio of the
    medians of the (detached) rendered depth and the prior over the rays of image i in
    the batch (the paper does not say against what the median is taken; we use the
    rendered depth so that no sensor depth is needed — see the README).

    Args:
        depth_pred: (R,) rendered z-depth.
        depth_prior: (R,) monocular depth.
        image_ids: (R,) image index of each ray.
    Returns:
        (R,) per-ray loss.

    Example: D = (1, 2, 3), D_hat = (0.5, 1, 2) in one image -> s = 2/1 = 2,
    L = (|1-1|, |2-2|, |4-3|) = (0, 0, 1).
    """
    scale = per_image_median_scale(depth_pred.detach(), depth_prior, image_ids)
    return torch.abs(scale * depth_prior - depth_pred)


def eikonal_loss(gradients: Tensor) -> Tensor:
    """Eikonal term ( ||grad f(x)||_2 - 1 )^2 per sample; shape (..., 3) -> (...)."""
    return (gradients.norm(2, dim=-1) - 1.0) ** 2
