"""The plugin's SDF field: nerfstudio's ``SDFField`` (NeuS density) without the tinycudann requirement.

What it changes in the host, and only that:

* nerfstudio 1.1.5's ``SDFField.__init__`` builds ``tcnn.Encoding`` whenever
  ``encoding_type == "hash"`` (its default), even with ``use_grid_feature=False``, so it
  cannot be constructed on a machine without tinycudann (``patches/0001`` fixes the
  host). Here the host constructor is handed a copy of the config with
  ``encoding_type="periodic"`` (a value for which it builds nothing), and
  ``initialize_geo_layers`` installs the grid itself: nerfstudio's ``HashEncoding`` with
  the tcnn backend when importable, otherwise the plugin's pure-PyTorch ``HashGrid``
  (``casa_plugin.core.hashgrid``: nerfstudio's torch backend batched over levels and
  corners, bit-identical features, explicit first and second derivatives, the same
  parameter), or a zero-width placeholder when the grid is off (the MonoSDF-MLP setting).
* Nothing else: positional encodings (6 frequencies for positions, 4 for view
  directions, hard-coded in the host), the 8x256 Softplus(beta=100) geometry MLP with a
  skip at layer 4, weight norm, the inside-outside geometric initialisation, the colour
  MLP and the NeuS density (``LearnedVariance`` inv_s, ``get_alpha``) are the host's own
  code, inherited — so later mechanisms (CALADT) subclass exactly the host path.
"""

from __future__ import annotations

import contextlib
import dataclasses
from dataclasses import dataclass, field
from typing import Dict, Iterator, Literal, Optional, Tuple, Type

import numpy as np
import torch
from torch import Tensor, nn

from nerfstudio.field_components.encodings import HashEncoding
from nerfstudio.cameras.rays import RaySamples
from nerfstudio.field_components.field_heads import FieldHeadNames
from nerfstudio.fields.sdf_field import SDFField, SDFFieldConfig

from casa_plugin.core.hashgrid import HashGrid
from casa_plugin.core.softplus import Softplus, softplus_vjp


class _NoGridFeature(nn.Module):
    """Placeholder for the host's ``self.encoding`` when the grid is off (0 features)."""

    n_output_dims = 0

    def forward(self, positions: torch.Tensor) -> torch.Tensor:  # pragma: no cover - never called by the host
        return positions.new_zeros((*positions.shape[:-1], 0))


class _GridFeature(nn.Module):
    """A hash-grid encoding exposing the ``n_output_dims`` attribute the host reads.

    ``grid`` is nerfstudio's ``HashEncoding`` (tcnn) or the plugin's batched pure-PyTorch
    ``HashGrid`` (the same features, parameter name and shape), so the state-dict key
    ``encoding.grid.hash_table`` is the same for both.
    """

    def __init__(self, encoding: nn.Module) -> None:
        super().__init__()
        self.grid = encoding
        self.n_output_dims = encoding.get_out_dim()

    def forward(self, positions: torch.Tensor) -> torch.Tensor:
        return self.grid(positions)


def tcnn_available() -> bool:
    """True when tinycudann imports (checked lazily, never at plugin import)."""
    from nerfstudio.field_components.encodings import TCNN_EXISTS

    return bool(TCNN_EXISTS)


_SAID: set = set()


def _say_grid_backend(use_tcnn: bool, requested: str) -> None:
    """Print the hash grid's backend once per process and choice (training, evaluation and extraction build a
    field each)."""
    key = (use_tcnn, requested)
    if key in _SAID:
        return
    _SAID.add(key)
    if use_tcnn:
        print(f"casa: hash grid: tinycudann (grid-implementation {requested})", flush=True)
    else:
        why = "tinycudann is not importable" if requested == "auto" else "grid-implementation torch"
        print(f"casa: hash grid: pure PyTorch ({why})", flush=True)


@dataclass
class CasaSDFFieldConfig(SDFFieldConfig):
    """SDF field of casa-sdf (MonoSDF / CASA-SDF paper architecture by default).

    Defaults follow the paper's Implementation Details and MonoSDF's ScanNet recipe: 8-layer,
    256-wide Softplus geometry MLP with a 256-d feature, 4-layer colour MLP, positional
    encoding with 6 (positions) / 4 (directions) frequencies, weight norm, inside-outside
    geometric initialisation, no feature grid.
    """

    _target: Type = field(default_factory=lambda: CasaSDFField)
    num_layers: int = 8
    """Number of layers of the geometry MLP (paper: 8)."""
    hidden_dim: int = 256
    """Width of the geometry MLP (paper: 256)."""
    geo_feat_dim: int = 256
    """Dimension of the geometry feature passed to the colour MLP (paper: 256)."""
    num_layers_color: int = 4
    """Number of layers of the colour MLP (paper: 4)."""
    hidden_dim_color: int = 256
    """Width of the colour MLP."""
    bias: float = 0.9
    """Radius of the geometric-initialisation sphere (MonoSDF ScanNet: 0.9, Replica: 0.6)."""
    inside_outside: bool = True
    """Indoor scene: the SDF is positive inside the initial sphere (the room's free space)."""
    beta_init: float = 0.3
    """Initial NeuS variance parameter: inv_s = exp(10 * beta_init) (NeuS's init_val 0.3 -> inv_s ~ 20)."""
    use_grid_feature: bool = False
    """Concatenate multi-resolution hash-grid features to the positional encoding (off in MonoSDF-MLP)."""
    grid_implementation: Literal["auto", "tcnn", "torch"] = "auto"
    """Backend of the hash grid: tcnn when importable ('auto'), or always the pure-PyTorch one."""


class CasaSDFField(SDFField):
    """nerfstudio ``SDFField`` that builds on CPU and GPU without tinycudann (see module docstring)."""

    config: CasaSDFFieldConfig

    def __init__(self, config: CasaSDFFieldConfig, *args, **kwargs) -> None:
        # The host reads `encoding_type` only to decide whether to build tcnn.Encoding;
        # "periodic" makes it build nothing, and initialize_geo_layers builds the grid.
        host_config = dataclasses.replace(config, encoding_type="periodic")
        self._grid_config = config
        super().__init__(host_config, *args, **kwargs)
        self.config = config
        self._evaluated: Optional[Tuple[Tensor, Tensor, Tensor]] = None  # see ``evaluated``
        # the host's Softplus(beta=100), same values and first derivative, with the explicit second
        # derivative that the eikonal / normal losses take every step (casa_plugin.core.softplus)
        self.softplus = Softplus(beta=self.softplus.beta, threshold=self.softplus.threshold)

    def checkpoint_extras(self) -> Dict[str, object]:
        """The field's own entries for a checkpoint, beside the pipeline's state (none here; CALADT's xi lattice)."""
        return {}

    def restore_checkpoint_extras(self, checkpoint: Dict[str, object]) -> None:
        """Take back the entries of :meth:`checkpoint_extras` from a loaded checkpoint (nothing here)."""

    def _build_grid(self) -> nn.Module:
        cfg = self._grid_config
        if not cfg.use_grid_feature:
            return _NoGridFeature()
        if cfg.grid_implementation == "tcnn" and not tcnn_available():
            raise RuntimeError(
                "grid_implementation='tcnn' but tinycudann is not importable; "
                "use --pipeline.model.sdf-field.grid-implementation torch (or auto)"
            )
        use_tcnn = cfg.grid_implementation == "tcnn" or (cfg.grid_implementation == "auto" and tcnn_available())
        _say_grid_backend(use_tcnn, cfg.grid_implementation)
        if not use_tcnn:
            # nerfstudio's torch backend, batched over levels and corners with explicit derivatives
            # (casa_plugin.core.hashgrid): the same features, table layout and initialisation
            return _GridFeature(HashGrid(num_levels=cfg.num_levels, min_res=cfg.base_res, max_res=cfg.max_res,
                                         log2_hashmap_size=cfg.log2_hashmap_size,
                                         features_per_level=cfg.features_per_level))
        encoding = HashEncoding(
            num_levels=cfg.num_levels,
            min_res=cfg.base_res,
            max_res=cfg.max_res,
            log2_hashmap_size=cfg.log2_hashmap_size,
            features_per_level=cfg.features_per_level,
            implementation="tcnn",
            interpolation="Smoothstep" if cfg.smoothstep else "Linear",
        )
        return _GridFeature(encoding)

    def initialize_geo_layers(self) -> None:
        self.encoding = self._build_grid()
        super().initialize_geo_layers()

    # ------------------------------------------------------------------ outputs from evaluated geometry

    def geometry_and_gradient(self, inputs: Tensor) -> Tuple[Tensor, Tensor]:
        """Geometry output (n, 1 + geo_feat_dim) and SDF gradient d sdf / dx (n, 3) at positions (n, 3).

        The host's ``forward_geonetwork`` (the same operations, so the same values) and the gradient
        that the host takes with ``autograd.grad(sdf, x, create_graph=True)``, with the MLP's part
        written out: back through the layers, g <- (g * softplus'(z)) W (the skip layer's input split
        and divided by sqrt 2 as in the forward), starting from the SDF row of the last weight instead
        of a one-hot product with the whole output layer. Only the input encoding (identity,
        positional encoding, hash grid through the contraction) is differentiated by autograd, so the
        loss's backward runs through the MLP's written-out gradient once instead of through autograd's
        backward of its backward. Used only where ``forward_geonetwork`` is the host's (see the model).
        """
        inputs = inputs.detach().requires_grad_(True)
        with torch.enable_grad():
            if self.use_grid_feature:
                positions = (self.spatial_distortion(inputs) + 2.0) / 4.0
                feature = self.encoding(positions)
            else:
                feature = torch.zeros_like(inputs[:, :1].repeat(1, self.encoding.n_output_dims))
            encoded = torch.cat((inputs, self.position_encoding(inputs), feature), dim=-1)
            h = encoded
            pre_activations, weights, skip_widths = [], [], {}
            for layer in range(0, self.num_layers - 1):
                lin = getattr(self, "glin" + str(layer))
                if layer in self.skip_in:
                    skip_widths[layer] = h.shape[-1]
                    h = torch.cat([h, encoded], 1) / np.sqrt(2)
                h = lin(h)
                weights.append(lin.weight)  # weight norm: the weight of this call (g v / |v|)
                if layer < self.num_layers - 2:
                    pre_activations.append(h)
                    h = self.softplus(h)
            hidden = h
            g = weights[-1][0].expand(inputs.shape[0], -1)  # d sdf / d (last hidden activation)
            grad_encoded = None
            for layer in range(self.num_layers - 3, -1, -1):
                g = softplus_vjp(g, pre_activations[layer], self.softplus.beta, self.softplus.threshold)
                g = g @ weights[layer]
                if layer in self.skip_in:
                    g_skip = g[:, skip_widths[layer]:] / np.sqrt(2)
                    grad_encoded = g_skip if grad_encoded is None else grad_encoded + g_skip
                    g = g[:, :skip_widths[layer]] / np.sqrt(2)
            grad_encoded = g if grad_encoded is None else grad_encoded + g
        (gradients,) = torch.autograd.grad(encoded, inputs, grad_outputs=grad_encoded, create_graph=True)
        return hidden, gradients

    @contextlib.contextmanager
    def evaluated(self, inputs: Tensor, hidden: Tensor, gradients: Tensor) -> Iterator[None]:
        """While open, ``get_outputs`` (``self(ray_samples, ...)``) takes the samples' geometry from
        here instead of evaluating it: positions (n, 3), geometry output (n, 1 + geo_feat_dim) and SDF
        gradients (n, 3), in the order of the ray samples it is given. Subclasses that wrap
        ``get_outputs`` (CALADT) keep their wrapping."""
        self._evaluated = (inputs, hidden, gradients)
        try:
            yield
        finally:
            self._evaluated = None

    def get_outputs(self, ray_samples: RaySamples, density_embedding: Optional[Tensor] = None,
                    return_alphas: bool = False) -> Dict[FieldHeadNames, Tensor]:
        evaluated = self._evaluated
        if evaluated is None:
            return super().get_outputs(ray_samples, density_embedding=density_embedding, return_alphas=return_alphas)
        return self.outputs_from_geometry(ray_samples, *evaluated, return_alphas=return_alphas)

    def outputs_from_geometry(self, ray_samples: RaySamples, inputs: Tensor, hidden: Tensor, gradients: Tensor,
                              return_alphas: bool = False) -> Dict[FieldHeadNames, Tensor]:
        """The rest of the host's ``get_outputs`` given the samples' positions (n, 3), geometry output
        (n, 1 + geo_feat_dim) and SDF gradients (n, 3) in the order of ``ray_samples``: colour, normals,
        NeuS alpha — the same operations on the same values as the host."""
        if ray_samples.camera_indices is None:
            raise AttributeError("Camera indices are not provided.")
        camera_indices = ray_samples.camera_indices.squeeze()
        directions_flat = ray_samples.frustums.directions.reshape(-1, 3)
        sdf, geo_feature = torch.split(hidden, [1, self.config.geo_feat_dim], dim=-1)
        rgb = self.get_colors(inputs, directions_flat, gradients, geo_feature, camera_indices)
        shape = ray_samples.frustums.directions.shape[:-1]
        rgb, sdf, gradients = rgb.view(*shape, -1), sdf.view(*shape, -1), gradients.view(*shape, -1)
        outputs = {FieldHeadNames.RGB: rgb, FieldHeadNames.SDF: sdf,
                   FieldHeadNames.NORMALS: torch.nn.functional.normalize(gradients, p=2, dim=-1),
                   FieldHeadNames.GRADIENT: gradients}
        if return_alphas:
            outputs[FieldHeadNames.ALPHA] = self.get_alpha(ray_samples, sdf, gradients)
        return outputs
