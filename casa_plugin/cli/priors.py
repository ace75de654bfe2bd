"""``casa priors``: write the canonical monocular priors of a dataset.

    casa priors --data DIR --from-dir PRIORS          # maps from any estimator (.npy / .png)
    casa priors --data DIR --depth-normal omnidata --checkpoint pretrained_models/   # both official files
    casa priors --data DIR --depth-normal omnidata \\
        --depth-checkpoint omnidata_dpt_depth_v2.ckpt --normal-checkpoint omnidata_dpt_normal_v2.ckpt

Canonical priors: depth (H, W) and normals (3, H, W) in [0, 1] ((n + 1) / 2, OpenCV camera
frame), written to DIR/mono_priors/ and recorded in meta_data.json (rewritten atomically).
Checkpoints are read from local files only; nothing is downloaded.
"""

from __future__ import annotations

import argparse
from pathlib import Path


def add_parser(subparsers) -> None:
    p = subparsers.add_parser("priors", help="write monocular depth/normal priors (import a folder, or Omnidata)",
                              description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--data", type=Path, required=True, metavar="DIR", help="dataset folder (meta_data.json)")
    src = p.add_mutually_exclusive_group(required=True)
    src.add_argument("--from-dir", type=Path, metavar="PRIORS", help="folder of depth/normal maps to import")
    src.add_argument("--depth-normal", choices=["omnidata"], help="run an estimator from local checkpoints")
    g = p.add_argument_group("--from-dir import")
    g.add_argument("--depth-name", default=None, metavar="TEMPLATE",
                   help="depth file name without extension, e.g. '{stem}_depth' or 'depth/{name}' ({stem} = RGB "
                        "stem without _rgb, {name} = RGB stem); default: tries the usual names")
    g.add_argument("--normal-name", default=None, metavar="TEMPLATE",
                   help="normal file name template (as --depth-name)")
    g.add_argument("--normal-range", default="auto", choices=["auto", "signed", "unsigned"],
                   help="normals stored in [-1, 1] (signed) or as (n + 1) / 2 (unsigned); default: detected")
    g.add_argument("--normal-axes", default="auto", choices=["auto", "opencv", "opengl"],
                   help="camera axes of the normals (opengl: y up, z back); default: detected and checked")
    g.add_argument("--trust-axes", action="store_true", help="skip the per-axis check against depth-derived normals")
    g.add_argument("--depth-kind", default="auto", choices=["auto", "depth", "disparity"],
                   help="z-depth or inverse depth (Depth-Anything, MiDaS); default: detected")
    g.add_argument("--depth-scale", type=float, default=1.0, help="multiplies stored depth values (default: 1)")
    o = p.add_argument_group("--depth-normal omnidata")
    o.add_argument("--checkpoint", type=Path, default=None, metavar="PATH",
                   help="a folder holding omnidata_dpt_depth_v2.ckpt and/or omnidata_dpt_normal_v2.ckpt (the official "
                        "names), or one checkpoint file (its task is read from it)")
    o.add_argument("--depth-checkpoint", type=Path, default=None, help="local omnidata_dpt_depth_v2.ckpt")
    o.add_argument("--normal-checkpoint", type=Path, default=None, help="local omnidata_dpt_normal_v2.ckpt")
    o.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")
    p.set_defaults(func=run)


def run(args) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin.dataset.sdf_layout import ConversionError

    if args.from_dir is not None:
        from casa_plugin.dataset.priors_import import ImportOptions, import_priors

        opts = ImportOptions(depth_template=args.depth_name, normal_template=args.normal_name,
                             normal_range=args.normal_range, normal_axes=args.normal_axes, trust_axes=args.trust_axes,
                             depth_kind=args.depth_kind, depth_scale=args.depth_scale)
        try:
            import_priors(args.data, args.from_dir, opts)
        except ConversionError as err:
            raise CasaError(str(err)) from None
        return 0
    try:
        from casa_plugin.omnidata.run import OmnidataError, write_omnidata_priors
    except ImportError:
        raise CasaError("--depth-normal omnidata is not available in this installation; compute the priors with "
                        "another tool and import them with --from-dir") from None
    if args.depth_checkpoint is None and args.normal_checkpoint is None and args.checkpoint is None:
        raise CasaError("--depth-normal omnidata needs --checkpoint, --depth-checkpoint or --normal-checkpoint "
                        "(local files: omnidata_dpt_depth_v2.ckpt, omnidata_dpt_normal_v2.ckpt)")
    try:
        write_omnidata_priors(args.data, depth_checkpoint=args.depth_checkpoint,
                              normal_checkpoint=args.normal_checkpoint, checkpoint=args.checkpoint,
                              device=args.device)
    except (OmnidataError, ConversionError) as err:
        raise CasaError(str(err)) from None
    return 0
