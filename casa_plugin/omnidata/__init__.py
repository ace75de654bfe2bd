"""Omnidata monocular priors (Eftekhar et al., ICCV 2021): the DPT-Hybrid depth and normal
networks, clean room, loading the official ``omnidata_dpt_depth_v2.ckpt`` /
``omnidata_dpt_normal_v2.ckpt`` strictly (see :mod:`casa_plugin.omnidata.model`). No weights
are shipped or downloaded: the backbone is built with timm (``pretrained=False``) and every
parameter comes from the local checkpoint.

Public API: :class:`DPTHybrid`, :func:`load_omnidata`, :func:`predict`,
:class:`OmnidataCheckpointError`; ``casa priors --depth-normal omnidata`` runs
:func:`casa_plugin.omnidata.run.write_omnidata_priors`.

Importing this package is cheap; torch and timm are imported when it is used.
"""

__all__ = ["DPTHybrid", "OmnidataCheckpointError", "load_omnidata", "predict"]


def __getattr__(name):
    if name in __all__:
        from . import model

        return getattr(model, name)
    raise AttributeError(name)
