"""Small helpers shared by tests (importable as `tests_helpers`; pytest puts tests/ on sys.path)."""

from __future__ import annotations

import torch

from nerfstudio.cameras.rays import Frustums, RaySamples


def ray_samples(num_rays: int = 6, num_samples: int = 16, seed: int = 1) -> RaySamples:
    """Deterministic ray samples from points inside [-0.5, 0.5]^3 along random directions."""
    g = torch.Generator().manual_seed(seed)
    origins = (torch.rand(num_rays, 1, 3, generator=g) - 0.5).expand(num_rays, num_samples, 3)
    dirs = torch.nn.functional.normalize(torch.randn(num_rays, 1, 3, generator=g), dim=-1).expand(-1, num_samples, -1)
    t = torch.linspace(0.05, 1.5, num_samples + 1)
    starts = t[:-1].expand(num_rays, -1)[..., None]
    ends = t[1:].expand(num_rays, -1)[..., None]
    frustums = Frustums(origins=origins.contiguous(), directions=dirs.contiguous(), starts=starts.contiguous(),
                        ends=ends.contiguous(), pixel_area=torch.ones(num_rays, num_samples, 1))
    cams = torch.zeros(num_rays, num_samples, 1, dtype=torch.long)
    return RaySamples(frustums=frustums, camera_indices=cams, deltas=(ends - starts).contiguous())
