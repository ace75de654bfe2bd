"""``casa-monosdf``: the MonoSDF-style baseline on nerfstudio's NeuS model.

One training step, top to bottom (all but the prior losses are the host's NeuS code):
sample (NeuSSampler) -> field (sdf, normals, NeuS alpha) -> weights -> render (rgb, depth,
normal) -> losses: L_rgb + lambda_eik L_eik + mean_r w(r) (lambda_n L_normal(r) + lambda_d L_depth(r)) (casa-sdf's
``--pipeline.model.saua.reduction sum`` takes the paper's sum over the rays instead of the mean).

The baseline's per-ray prior weight w(r) is 1 (``prior_weights`` returns None). CASA-SDF's
model subclasses this one and overrides ``prior_weights`` (SAUA) and the field (CALADT);
with those switched off the two models run exactly the same code.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, Iterator, Literal, Optional, Tuple, Type

import torch
from torch import Tensor

from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.fields.sdf_field import SDFField
from nerfstudio.model_components.ray_samplers import NeuSSampler
from nerfstudio.models.neus import NeuSModel, NeuSModelConfig
from nerfstudio.utils import colormaps
from nerfstudio.utils.rich_utils import CONSOLE

from casa_plugin.core import prior_losses
from casa_plugin.ns.keys import NORMALS, PRIOR_MASK, PSI, RGB_WEIGHT, SHARPNESS, XI
from casa_plugin.ns.field import CasaSDFField, CasaSDFFieldConfig
from casa_plugin.ns.host_memory import keep_freed_memory
from casa_plugin.ns.settings import first_problem, flag, integer_problem, number_problem, refuse_problem


@dataclass
class CasaMonoSDFModelConfig(NeuSModelConfig):
    """MonoSDF-style baseline: NeuS density + monocular depth/normal priors, indoor settings.

    Defaults are the CASA-SDF paper's recipe (Implementation Details); ``configs/*.toml``
    holds the named recipes (e.g. ``cpu``) as flag sets over these defaults.
    """

    _target: Type = field(default_factory=lambda: CasaMonoSDFModel)
    sdf_field: CasaSDFFieldConfig = field(default_factory=CasaSDFFieldConfig)
    """SDF field (pure-PyTorch capable; paper architecture by default)."""
    background_model: Literal["grid", "mlp", "none"] = "none"
    """Indoor scenes are closed: no background model (MonoSDF)."""
    eikonal_loss_mult: float = 0.05
    """lambda_eik, weight of the eikonal loss (paper: 0.05)."""
    mono_normal_loss_mult: float = 0.003
    """lambda_n, weight of the monocular normal loss (paper: 0.003; MonoSDF with l1-cos: 0.05)."""
    mono_depth_loss_mult: float = 0.005
    """lambda_d, weight of the monocular depth loss (paper: 0.005; MonoSDF with scale-shift: 0.1)."""
    normal_loss: Literal["cosine", "l1-cos"] = "cosine"
    """Normal prior loss per ray: 'cosine' = |1 - n_hat.N| (paper); 'l1-cos' = ||N - n_hat||_1 + 1 - n_hat.N
    (MonoSDF / nerfstudio's monosdf_normal_loss)."""
    depth_loss: Literal["median-l1", "scale-shift"] = "median-l1"
    """Depth prior loss per ray: 'median-l1' = |s_i D_hat - D| with per-image median scaling (paper);
    'scale-shift' = 0.5 (s_i D + t_i - (50 D_hat + 0.5))^2 with per-image least squares (MonoSDF).
    Both align per image, so rays of a batch should come from one image (the default sampler does this)."""
    sensor_depth_loss_mult: float = 0.0
    """Weight of an L1 loss between the rendered z-depth and the dataset's sensor depth, holes (0) masked
    (sdfstudio's sensor-depth L1; casa_plugin.core.sensor_depth). 0 = off (the paper's recipe); needs
    sensor_depth_path in every frame."""
    cos_anneal_end: int = 50000
    """Steps over which NeuS's cos-anneal ratio grows from 0 to 1 (hard-coded 50000 in the host)."""
    num_samples: int = 64
    """Uniform samples per ray of the NeuS sampler."""
    num_samples_importance: int = 64
    """Importance samples per ray of the NeuS sampler."""
    reuse_upsampling_sdf: bool = True
    """Evaluate each sample's geometry once: the NeuS up-sampler's SDF evaluations (with the graph) are
    the field pass's (the same values and samples as the host's sampler-then-field path, one network
    evaluation fewer for 3/4 of the samples; False = the host's path)."""
    lpips_alexnet_weights: Optional[Path] = None
    """Local torchvision AlexNet weights (alexnet-owt-7be5be79.pth) for LPIPS; without it LPIPS is
    reported as unavailable (nothing is downloaded)."""

    def __post_init__(self) -> None:
        refuse_problem(self)

    def problem(self) -> Optional[str]:
        """What is wrong with the loss weights and sample counts, in one line naming the flag, or None
        (:mod:`casa_plugin.ns.settings`). A multiplier of 0 turns its loss off."""
        return first_problem(
            *(number_problem(getattr(self, name), flag("model", name), low=0.0, why="a loss weight; 0 turns it off")
              for name in ("eikonal_loss_mult", "mono_normal_loss_mult", "mono_depth_loss_mult",
                           "sensor_depth_loss_mult")),
            integer_problem(self.num_samples, flag("model", "num_samples"), 1),
            integer_problem(self.num_samples_importance, flag("model", "num_samples_importance"), 0),
            integer_problem(self.cos_anneal_end, flag("model", "cos_anneal_end"), 0),
        )


class HostLPIPS:
    """What the host's surface model calls as ``self.lpips(image, rgb)``, built offline.

    A plain object, not an ``nn.Module``: the metric's network is then not part of the
    model's state dict, so checkpoints are the same with or without local LPIPS weights
    (and casa-monosdf / casa-sdf checkpoints load strictly into each other). The network
    follows the device of its inputs. Unavailable -> returns NaN, which
    ``get_image_metrics_and_images`` removes (absent, never NaN in a report).
    """

    def __init__(self, weights: Optional[Path]) -> None:
        from casa_plugin.ns.lpips import OfflineLPIPS

        self.net = OfflineLPIPS(weights)

    @property
    def available(self) -> bool:
        return self.net.available

    @property
    def reason(self) -> str:
        return self.net.reason

    def __call__(self, img1: Tensor, img2: Tensor) -> Tensor:
        if not self.available:
            return torch.tensor(float("nan"), device=img1.device)
        self.net.to(img1.device)
        return self.net(img1, img2)


@contextlib.contextmanager
def _offline_lpips(weights: Optional[Path]) -> Iterator[None]:
    """While the host's populate_modules runs, make torchmetrics' LPIPS constructor offline.

    ``SurfaceModel.populate_modules`` imports and instantiates
    ``torchmetrics.image.lpip.LearnedPerceptualImagePatchSimilarity`` (which downloads AlexNet)
    inside the function; substituting the attribute for the duration of that call is the
    narrowest way to keep the host's code path (see patches/0003 for the upstream fix).
    """
    import torchmetrics.image.lpip as lpip_module

    original = lpip_module.LearnedPerceptualImagePatchSimilarity
    lpip_module.LearnedPerceptualImagePatchSimilarity = lambda *args, **kwargs: HostLPIPS(weights)  # type: ignore
    try:
        yield
    finally:
        lpip_module.LearnedPerceptualImagePatchSimilarity = original


class CasaMonoSDFModel(NeuSModel):
    """NeuS + monocular priors (MonoSDF recipe), per-ray prior losses."""

    config: CasaMonoSDFModelConfig

    def populate_modules(self) -> None:
        # CPU steps reuse their large temporaries instead of page-faulting fresh ones (host_memory): in a process
        # of nerfstudio's own commands only with CASA_MALLOC_TUNING=1 (casa's commands apply it at their start)
        keep_freed_memory(by_default=False)
        with _offline_lpips(self.config.lpips_alexnet_weights):
            super().populate_modules()
        self.anneal_end = self.config.cos_anneal_end
        if not self.lpips.available:
            CONSOLE.print(f"[yellow]LPIPS unavailable: {self.lpips.reason}")

    def checkpoint_extras(self) -> Dict[str, object]:
        """Entries the trainer writes beside the pipeline's state in every checkpoint: the field's own."""
        return self.field.checkpoint_extras()

    def restore_checkpoint_extras(self, checkpoint: Dict[str, object]) -> None:
        """Hand a loaded checkpoint's extra entries back to the field."""
        self.field.restore_checkpoint_extras(checkpoint)

    def get_param_groups(self):
        groups = super().get_param_groups()
        if self.config.background_model == "none":
            groups.pop("field_background")  # the host's frozen placeholder; nothing to optimise
        return groups

    # ------------------------------------------------------------------ rendering

    def _reuses_upsampling_sdf(self) -> bool:
        """Whether the field takes evaluated geometry (the plugin's fields, with the host's geometry
        network, which ``geometry_and_gradient`` restates) and the sampler is the host's."""
        return (isinstance(self.field, CasaSDFField) and type(self.sampler) is NeuSSampler
                and type(self.field).forward_geonetwork is SDFField.forward_geonetwork)

    def _sample_and_forward_reusing_sdf(self, ray_bundle) -> Dict:
        """The host's NeuS sampling and field pass, with each sample's geometry evaluated once.

        The host's up-sampler (``NeuSSampler.generate_ray_samples``) evaluates the SDF of the
        uniform samples and of each up-sampling draw but the last without a graph, then the field
        pass evaluates all samples again with one. Here each draw is evaluated once, with the
        graph and its SDF gradient (``CasaSDFField.geometry_and_gradient``), in the sampler's order
        of operations (the same random draws, the same SDF values for the up-sampling, which only
        reads them detached), and the field pass reuses those evaluations: every draw's geometry
        and gradient are gathered into the merged order with the sampler's own merge indices and
        handed to the field's own ``get_outputs`` (``CasaSDFField.evaluated``), so that CALADT's
        field, which wraps it, runs this same path. The host's sampler is pinned by tests/test_host_pins.py.
        """
        sampler = self.sampler
        ray_samples = sampler.uniform_sampler(ray_bundle, num_samples=sampler.num_samples)
        new_samples = ray_samples
        inputs, hiddens, grads = [], [], []
        order: Optional[Tensor] = None  # (R, S): each merged sample's row in the draws' concatenation
        sdf: Optional[Tensor] = None
        sorted_index: Optional[Tensor] = None
        evaluated = 0

        def evaluate(samples) -> Tuple[Tensor, Tensor]:
            nonlocal evaluated
            x = samples.frustums.get_start_positions().view(-1, 3)
            hidden, grad = self.field.geometry_and_gradient(x)
            inputs.append(x)
            hiddens.append(hidden)
            grads.append(grad)
            count = samples.shape[-1]
            rows = torch.arange(evaluated, evaluated + count, device=x.device).expand(samples.shape[0], -1)
            evaluated += count
            return hidden.view(*samples.shape, -1)[..., :1].detach(), rows

        for step in range(sampler.num_upsample_steps):
            new_sdf, rows = evaluate(new_samples)
            if sorted_index is None:
                sdf, order = new_sdf, rows
            else:
                sdf = torch.gather(torch.cat([sdf.squeeze(-1), new_sdf.squeeze(-1)], -1), 1, sorted_index).unsqueeze(-1)
                order = torch.gather(torch.cat([order, rows], -1), 1, sorted_index)
            alphas = sampler.rendering_sdf_with_fixed_inv_s(ray_samples, sdf.reshape(ray_samples.shape),
                                                            inv_s=sampler.base_variance * 2**step)
            weights = ray_samples.get_weights_and_transmittance_from_alphas(alphas[..., None], weights_only=True)
            weights = torch.cat((weights, torch.zeros_like(weights[:, :1])), dim=1)
            new_samples = sampler.pdf_sampler(ray_bundle, ray_samples, weights,
                                              num_samples=sampler.num_samples_importance // sampler.num_upsample_steps)
            ray_samples, sorted_index = sampler.merge_ray_samples(ray_bundle, ray_samples, new_samples)
        if sorted_index is None:  # no up-sampling
            _, order = evaluate(new_samples)
        else:  # the last draw, which the host's sampler never evaluates
            _, rows = evaluate(new_samples)
            order = torch.gather(torch.cat([order, rows], -1), 1, sorted_index)

        num_rays = order.shape[0]
        flat = (order + torch.arange(num_rays, device=order.device)[:, None] * evaluated).reshape(-1)
        per_ray = lambda tensors: torch.cat([t.reshape(num_rays, -1, t.shape[-1]) for t in tensors], 1)  # noqa: E731
        take = lambda tensors: per_ray(tensors).reshape(num_rays * evaluated, -1).index_select(0, flat)  # noqa: E731
        with self.field.evaluated(take(inputs), take(hiddens), take(grads)):
            field_outputs = self.field(ray_samples, return_alphas=True)
        weights, transmittance = ray_samples.get_weights_and_transmittance_from_alphas(field_outputs[FieldHeadNames.ALPHA])
        return {"ray_samples": ray_samples, "field_outputs": field_outputs, "weights": weights,
                "bg_transmittance": transmittance[:, -1, :]}

    def sample_and_forward_field(self, ray_bundle):
        if self.config.reuse_upsampling_sdf and self._reuses_upsampling_sdf():
            result = self._sample_and_forward_reusing_sdf(ray_bundle)
        else:
            result = super().sample_and_forward_field(ray_bundle)
        # expected NeuS sharpness along each ray (a diagnostic; no gradient): per-sample s when
        # the field provides it (CALADT), else the global inv_s
        weights = result["weights"].detach()
        total = weights.sum(dim=-2).clamp_min(1e-6)
        per_sample = result["field_outputs"].get(SHARPNESS)
        if per_sample is None:
            inv_s = self.field.deviation_network.get_variance().detach()
            self._rendered_sharpness = torch.ones_like(weights[..., 0, :]) * inv_s
        else:
            self._rendered_sharpness = (weights * per_sample).sum(dim=-2) / total
        xi = result["field_outputs"].get(XI)
        self._rendered_xi = None if xi is None else (weights * xi).sum(dim=-2) / total
        return result

    def get_outputs(self, ray_bundle) -> Dict[str, Tensor]:
        outputs = super().get_outputs(ray_bundle)
        # shown by the viewer and written by ns-render / ns-export (each (R, 1), or (R, 3) for normals)
        outputs[SHARPNESS] = self._rendered_sharpness
        outputs[PSI] = self._rendered_sharpness / self.field.deviation_network.get_variance().detach()
        if self._rendered_xi is not None:
            outputs[XI] = self._rendered_xi
        if "normal_vis" in outputs:
            outputs[NORMALS] = outputs["normal_vis"]  # (n + 1) / 2 in [0, 1]: ns-export's default normal output
        self._rendered_sharpness = self._rendered_xi = None
        return outputs

    # ------------------------------------------------------------------ losses

    def prior_weights(self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]) -> Optional[Tensor]:
        """Per-ray prior weight w(r), shape (R,), or None for w = 1 (the baseline)."""
        return None

    def prior_reduction(self) -> str:
        """How a batch's weighted per-ray prior losses are reduced: 'mean' (MonoSDF, the host) or 'sum'."""
        return "mean"

    def prior_losses_per_ray(self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]) -> Dict[str, Tensor]:
        """Unweighted per-ray prior losses {'normal_loss': (R,), 'depth_loss': (R,)} (those enabled)."""
        losses: Dict[str, Tensor] = {}
        if "normal" in batch and self.config.mono_normal_loss_mult > 0.0:
            normal_prior = batch["normal"].to(self.device)
            form = (prior_losses.normal_loss_cosine if self.config.normal_loss == "cosine"
                    else prior_losses.normal_loss_l1_cos)
            losses["normal_loss"] = form(outputs["normal"], normal_prior)
        if "depth" in batch and self.config.mono_depth_loss_mult > 0.0:
            depth_prior = batch["depth"].to(self.device).reshape(-1)
            depth_pred = outputs["depth"].reshape(-1)
            image_ids = batch["indices"][:, 0].to(self.device)
            if self.config.depth_loss == "median-l1":
                losses["depth_loss"] = prior_losses.depth_loss_median_l1(depth_pred, depth_prior, image_ids)
            else:
                losses["depth_loss"] = prior_losses.depth_loss_scale_shift(depth_pred, depth_prior, image_ids)
        return losses

    def get_loss_dict(self, outputs, batch, metrics_dict=None) -> Dict[str, Tensor]:
        image = batch["image"].to(self.device)
        pred_image, image = self.renderer_rgb.blend_background_for_loss_computation(
            pred_image=outputs["rgb"], pred_accumulation=outputs["accumulation"], gt_image=image
        )
        if RGB_WEIGHT in batch:  # guided pixel sampling's importance weights (the unbiased form)
            weight = batch[RGB_WEIGHT].to(self.device).reshape(-1, 1)
            loss_dict = {"rgb_loss": (weight * (image - pred_image).abs()).mean()}
        else:
            loss_dict = {"rgb_loss": self.rgb_loss(image, pred_image)}
        if not self.training:
            return loss_dict
        loss_dict["eikonal_loss"] = (prior_losses.eikonal_loss(outputs["eik_grad"]).mean()
                                     * self.config.eikonal_loss_mult)
        per_ray = self.prior_losses_per_ray(outputs, batch)
        weights = self.prior_weights(outputs, batch)
        # MonoSDF's foreground_mask: no prior loss where mask <= 0.5 (the per-image depth alignment still
        # sees the masked rays; MonoSDF also leaves them out of its scale-shift fit)
        if PRIOR_MASK in batch:
            mask = batch[PRIOR_MASK].to(self.device).reshape(-1)
            weights = mask if weights is None else weights * mask
        mults = {"normal_loss": self.config.mono_normal_loss_mult, "depth_loss": self.config.mono_depth_loss_mult}
        summed = self.prior_reduction() == "sum"
        for name, loss in per_ray.items():
            weighted = loss if weights is None else weights * loss
            loss_dict[name] = (weighted.sum() if summed else weighted.mean()) * mults[name]
        if self.config.sensor_depth_loss_mult > 0.0:
            from casa_plugin.core.sensor_depth import sensor_depth_l1

            if "sensor_depth" not in batch:
                raise ValueError("--pipeline.model.sensor-depth-loss-mult > 0 but the batch has no sensor depth: the "
                                 "dataset needs sensor_depth_path in every frame (and include-sensor-depth True)")
            loss_dict["sensor_depth_loss"] = self.config.sensor_depth_loss_mult * sensor_depth_l1(
                outputs["depth"], batch["sensor_depth"].to(self.device))
        return loss_dict

    # ------------------------------------------------------------------ metrics

    def get_image_metrics_and_images(
        self, outputs: Dict[str, Tensor], batch: Dict[str, Tensor]
    ) -> Tuple[Dict[str, float], Dict[str, Tensor]]:
        metrics, images = super().get_image_metrics_and_images(outputs, batch)
        if not self.lpips.available:
            metrics.pop("lpips", None)  # unavailable is absent, never NaN
        # sharpness modulation Psi = s / inv_s - 1 in [0, 1] for lambda_H = 1 (0 = the global sharpness)
        inv_s = self.field.deviation_network.get_variance().detach()
        psi = (outputs[SHARPNESS] / inv_s - 1.0).clamp(0.0, 1.0)
        images[SHARPNESS] = colormaps.apply_colormap(psi, colormaps.ColormapOptions(normalize=False))
        return metrics, images
