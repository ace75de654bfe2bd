"""``casa synth``: generate a synthetic indoor dataset (sdfstudio / MonoSDF layout).

Example::

    casa synth --output data/synth_room --preset room --seed 0
    casa synth --output /tmp/tiny --preset tiny --seed 3 --width 96 --height 72 --force
"""

from __future__ import annotations

import argparse
from pathlib import Path

DESCRIPTION = """\
Generate a synthetic indoor scene (analytic boxes/cylinders in a room, metric GT) and
write it as an sdfstudio/MonoSDF dataset: RGB images, sensor depth in normalised units,
SIMULATED Omnidata-like monocular depth/normal priors (documented error model in
meta_data.json), a simulated AngMF-like kappa, per-pixel prior error masks, pairs.txt
and the metric GT mesh gt_mesh.ply. The same --seed gives byte-identical files.

presets:
  tiny    3 x 3 x 2.5 m room, one block, one thin pole; default 10 views at 64x48 (seconds)
  room    4.0 x 3.6 x 2.6 m room with table, chairs, lamp, shelf, frame; default 40 views
          at 160x120 (MonoSDF's real data is 384x384: use --width/--height)
  lounge  5.0 x 4.0 x 2.7 m lounge with sofa, coffee table, coat stand, slatted chairs,
          window frame, curtain rod, pendant lamp on a 6 mm cable; 40 views at 160x120
  office  6.0 x 4.5 x 2.8 m textured office (desk, monitor arm, star-base chair, tube
          radiator, coat rack, bookshelf, whiteboard), a walk-through camera loop, priors
          with a strong global low-frequency bias; 40 views at 160x120
  studio  3.4 x 3.0 x 2.5 m weakly textured studio (bar stools, side table on a pole, wire
          shelf, floor lamp, bed), close views, priors with strong local errors at edges
          and thin parts; 40 views at 160x120
Beside gt_mesh.ply, gt_mesh_parts.npz labels every GT face with its primitive and whether it
is a thin part (for `casa eval --parts`).

kappa (the simulated AngMF concentration behind U_sem; meta_data.json casa_synth.kappa
records the model and how well U_sem detects the wrong-prior pixels, as ROC AUC):
  --kappa-model visible  (default) from what an estimator can see in the image: edges and
                         depth discontinuities, surfaces thin in image space, weak texture,
                         grazing angles, distance, plus noise; never the prior's error
  --kappa-quality published|strong   the visible model's noise: published ~ AUC 0.75 (an
                         assumed figure: no published ROC AUC for AngMF was found), strong ~ 0.85
  --kappa-model oracle   from the prior's realised angular error (U_sem knows the answer;
                         the model of datasets written before 'visible')
"""


def add_parser(subparsers) -> argparse.ArgumentParser:
    from casa_plugin.synth.kappa import KAPPA_MODELS, KAPPA_QUALITIES
    from casa_plugin.synth.presets import PRESETS

    p = subparsers.add_parser(
        "synth",
        help="generate a synthetic indoor dataset with GT and simulated monocular priors",
        description=DESCRIPTION,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument("--output", "-o", required=True, type=Path, metavar="DIR",
                   help="dataset folder to create (must be absent or empty unless --force)")
    p.add_argument("--preset", choices=list(PRESETS), default="room", help="scene preset (default: room)")
    p.add_argument("--seed", type=int, default=0, help="random seed: layout jitter, cameras, priors (default: 0)")
    p.add_argument("--width", type=int, default=None, metavar="W",
                   help="image width in pixels (default: the preset's; alone, keeps the preset's aspect ratio)")
    p.add_argument("--height", type=int, default=None, metavar="H",
                   help="image height in pixels (default: the preset's; alone, keeps the preset's aspect ratio)")
    p.add_argument("--num-views", type=int, default=None, metavar="K", help="number of images (default: the preset's)")
    p.add_argument("--kappa-model", choices=list(KAPPA_MODELS), default=KAPPA_MODELS[0],
                   help="simulated AngMF kappa: from what the image shows, or an oracle of the prior's error "
                        "(default: %(default)s)")
    p.add_argument("--kappa-quality", choices=list(KAPPA_QUALITIES), default=KAPPA_QUALITIES[0],
                   help="noise level of the visible kappa model (default: %(default)s)")
    p.add_argument("--prior-error", action="append", default=[], metavar="NAME=VALUE",
                   help="replace one parameter of the preset's prior error model (repeatable), e.g. "
                        "depth_distortion_amplitude=0.1 for a stronger smooth global bias; the names and "
                        "values are recorded in meta_data.json casa_synth.error_model.parameters")
    p.add_argument("--force", action="store_true",
                   help="replace DIR if it already holds a dataset (a folder with meta_data.json)")
    p.set_defaults(func=run)
    return p


def run(args: argparse.Namespace) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin.synth import DatasetExistsError, SynthConfigError, generate_dataset

    prior_error = {}
    for item in args.prior_error:
        name, sep, value = item.partition("=")
        try:
            prior_error[name.strip()] = float(value)
        except ValueError:
            sep = ""
        if not sep:
            raise CasaError(f"--prior-error {item!r}: expected NAME=VALUE with a number, e.g. depth_distortion_amplitude=0.1")
    try:
        generate_dataset(args.output, preset=args.preset, seed=args.seed, width=args.width, height=args.height,
                         num_views=args.num_views, force=args.force, kappa_model=args.kappa_model,
                         kappa_quality=args.kappa_quality, prior_error=prior_error)
    except (DatasetExistsError, SynthConfigError) as err:
        raise CasaError(str(err)) from None
    except OSError as err:
        raise CasaError(f"could not write the dataset to {args.output}: {err}; check the path and free disk space") from None
    return 0
