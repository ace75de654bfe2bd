"""``casa report KIND``: diagnostic figures (matplotlib, Agg backend, no display needed).

Kinds are entries of :data:`REPORT_KINDS` (name -> :class:`ReportKind`); a new kind is one
more entry (``register_report``), each with its own arguments::

    casa report uncertainty --data DIR --image K --output fig.png   # RGB | U_sem | U_photo | U_total
    casa report annealing   --data DIR --output fig.png             # w_prior(tau) of Eq. saua
    casa report sharpness   --load-config RUN/config.yml            # the mesh coloured by s(x)
    casa report run         RUN_DIR [--reference METRICS.json]      # one HTML page of a run
    casa report priors      --data DIR [--output PRIORS.json]       # the depth prior's error vs sensor depth
    casa report priors      --data DIR --reference-mesh MESH.ply    # ... vs a reconstruction (no depth sensor)

The figures themselves are drawn in the library (``casa_plugin.experiments.figures``,
``casa_plugin.ns.sharpness_report``, ``casa_plugin.experiments.run_page``, ``casa_plugin.evaluation.prior_error``);
this module parses and prints.
"""

from __future__ import annotations

import argparse
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Dict


@dataclass
class ReportKind:
    """One ``casa report`` kind: its help line, its arguments and what it runs."""

    help: str
    add_arguments: Callable[[argparse.ArgumentParser], None]
    run: Callable[[argparse.Namespace], int]


#: report kinds, in the order ``casa report --help`` lists them
REPORT_KINDS: Dict[str, ReportKind] = {}


def register_report(name: str, kind: ReportKind) -> None:
    if name in REPORT_KINDS:
        raise ValueError(f"report kind {name!r} is already registered")
    REPORT_KINDS[name] = kind


def add_parser(subparsers) -> argparse.ArgumentParser:
    p = subparsers.add_parser("report", help="diagnostic figures (" + ", ".join(REPORT_KINDS) + ")",
                              description="Diagnostic figures written with matplotlib (Agg).")
    kinds = p.add_subparsers(dest="report_kind", metavar="KIND")
    kinds.required = True
    for name, kind in REPORT_KINDS.items():
        sp = kinds.add_parser(name, help=kind.help, description=kind.help)
        kind.add_arguments(sp)
        sp.set_defaults(func=kind.run)
    return p


def _common(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="dataset root (folder of meta_data.json)")
    p.add_argument("--uncertainty-dir", type=Path, default=None, metavar="D",
                   help="SAUA cache folder (default: DATA/casa_uncertainty)")
    p.add_argument("--output", "-o", required=True, type=Path, metavar="FIG", help="figure file (.png, .pdf, ...)")


def _load_cache(args):
    from casa_plugin.cli import CasaError
    from casa_plugin.dataset.validate import DataFormatError
    from casa_plugin.saua.cache import UncertaintyCacheError, dataset_cache

    try:
        return dataset_cache(args.data, args.uncertainty_dir)
    except (UncertaintyCacheError, DataFormatError) as err:
        raise CasaError(str(err)) from None


def _save(fig, path: Path) -> None:
    from casa_plugin.experiments.figures import save_figure

    print(f"casa report: wrote {save_figure(fig, path)}")


# --------------------------------------------------------------------- uncertainty
def _uncertainty_args(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--image", type=int, default=0, metavar="K", help="image index in meta_data.json (default: 0)")


def run_uncertainty(args: argparse.Namespace) -> int:
    """The paper's fusion figure: RGB, U_sem, U_photo, U_total = max(U_sem, U_photo)."""
    from casa_plugin.cli import CasaError
    from casa_plugin.experiments.figures import uncertainty_figure

    cache, rgbs = _load_cache(args)
    if not 0 <= args.image < len(rgbs):
        raise CasaError(f"--image {args.image} is out of range: the dataset has {len(rgbs)} images (0..{len(rgbs) - 1})")
    _save(uncertainty_figure(cache, rgbs, args.image), args.output)
    return 0


# ----------------------------------------------------------------------- annealing
def _annealing_args(p: argparse.ArgumentParser) -> None:
    # None = the paper's value, resolved by annealing_figure from casa_plugin.core.saua (one source of truth)
    _common(p)
    p.add_argument("--lambda-base", type=float, default=None, help="Eq. saua lambda_base (default: the paper's, 0.1)")
    p.add_argument("--eta", type=float, default=None, help="Eq. saua eta (default: the paper's, 4.0)")
    p.add_argument("--eps", type=float, default=None, help="Eq. saua epsilon (default: the paper's, 1e-3)")
    p.add_argument("--sources", choices=["sem", "photo", "both"], default="both",
                   help="which uncertainty forms U_total (default both = max fusion)")
    p.add_argument("--percentiles", type=float, nargs=2, default=(10.0, 90.0), metavar=("LO", "HI"),
                   help="U_total percentiles of the dataset drawn as confident / uncertain pixels (default 10 90)")


def run_annealing(args: argparse.Namespace) -> int:
    """w_prior(tau) = lambda_base exp(-eta tau / (1 - U_total + eps)) for a confident and an
    uncertain pixel (U_total percentiles of the whole dataset)."""
    from casa_plugin.experiments.figures import annealing_figure

    cache, _ = _load_cache(args)
    fig, pixels = annealing_figure(cache, args.lambda_base, args.eta, args.eps, args.sources, tuple(args.percentiles))
    for p in pixels:
        print(f"casa report: {p['label']} pixel (U_total {p['percentile']:g}th percentile = {p['u_total']:.4f}): "
              f"w(0) = {p['w0']:.4g}, w(0.5) = {p['w_half']:.4g}, w(1) = {p['w1']:.4g}, "
              f"halved at tau = {p['tau_halved']:.3f}")
    _save(fig, args.output)
    return 0


register_report("uncertainty", ReportKind(
    help="4-panel figure of one image: RGB, U_sem, U_photo, U_total (the paper's SAUA fusion figure)",
    add_arguments=_uncertainty_args, run=run_uncertainty))
register_report("annealing", ReportKind(
    help="w_prior(tau) of Eq. saua for confident and uncertain pixels of the dataset (U_total percentiles)",
    add_arguments=_annealing_args, run=run_annealing))


def _sharpness_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--load-config", required=True, type=Path, metavar="CONFIG", help="config.yml of a trained run")
    p.add_argument("--output", "-o", type=Path, default=None, metavar="FIG",
                   help="figure (.png; default: sharpness.png next to the config); .ply and .json are written beside it")
    p.add_argument("--resolution", type=int, default=256, help="marching-cubes grid (default: %(default)s)")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda when available)")


def run_sharpness(args: argparse.Namespace) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin.ns.checkpoint import CheckpointError
    from casa_plugin.ns.sharpness_report import sharpness_report

    output = args.output or args.load_config.parent / "sharpness.png"
    try:
        summary = sharpness_report(args.load_config, output, resolution=args.resolution, device=args.device)
    except (CheckpointError, ValueError) as err:
        raise CasaError(str(err)) from err
    print(f"casa report: sharpness s(x) in [{summary['s_min']:.2f}, {summary['s_max']:.2f}] (inv_s = "
          f"{summary['inv_s']:.2f}, max Psi_H = {summary['psi_max']:.3f}) on {summary['num_vertices']} vertices -> "
          f"{summary['png']}, {summary['ply']} (metric GT frame)")
    return 0


register_report("sharpness", ReportKind(
    help="the extracted mesh coloured by the NeuS sharpness s(x) = inv_s * Psi_H (the paper's sharpness figure)",
    add_arguments=_sharpness_args, run=run_sharpness))


# ----------------------------------------------------------------------------- run
def _run_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("run_dir", type=Path, metavar="RUN_DIR",
                   help="an ablation row folder (casa ablate: mesh.ply, metrics.json, run/<method>/run/) or a "
                        "nerfstudio run folder (config.yml; then pass --mesh and --metrics)")
    p.add_argument("--data", type=Path, default=None, metavar="DIR",
                   help="the dataset with gt_mesh.ply (default: the one the run's config names)")
    p.add_argument("--mesh", type=Path, default=None, metavar="MESH.ply", help="the mesh (metric GT frame; default: "
                   "RUN_DIR/mesh.ply of a row folder)")
    p.add_argument("--metrics", type=Path, default=None, metavar="METRICS.json",
                   help="its casa eval json (default: RUN_DIR/metrics.json of a row folder)")
    p.add_argument("--reference", type=Path, default=None, metavar="METRICS.json",
                   help="a second evaluation to compare with (a casa eval json or an ablation status.json)")
    p.add_argument("--reference-name", default="reference", help="its row's name in the table (default: %(default)s)")
    p.add_argument("--output", "-o", type=Path, default=None, metavar="PAGE.html",
                   help="the page (default: RUN_DIR/report.html)")
    p.add_argument("--no-sharpness", action="store_true", help="leave out the s(x) figure (it loads the trained model)")
    p.add_argument("--sharpness-resolution", type=int, default=96,
                   help="its marching-cubes grid (default: %(default)s)")


def run_run(args: argparse.Namespace) -> int:
    from casa_plugin.cli import CasaError
    from casa_plugin.experiments.run_page import RunPageError, write_run_page

    try:
        page = write_run_page(args.run_dir, args.output or args.run_dir / "report.html", data=args.data,
                              mesh=args.mesh, metrics=args.metrics,
                              reference=(args.reference_name, args.reference) if args.reference else None,
                              sharpness=not args.no_sharpness, sharpness_resolution=args.sharpness_resolution)
    except RunPageError as err:
        raise CasaError(str(err)) from None
    print(f"casa report: wrote {page} ({page.stat().st_size / 1e6:.1f} MB; open it in a browser)")
    return 0


register_report("run", ReportKind(
    help="one self-contained HTML page of a run: metrics, error maps (still and 3D), mesh, curve, SAUA, sharpness",
    add_arguments=_run_args, run=run_run))


# -------------------------------------------------------------------------- priors
def _priors_args(p: argparse.ArgumentParser) -> None:
    p.add_argument("--data", required=True, type=Path, metavar="DIR", help="dataset root (folder of meta_data.json)")
    p.add_argument("--output", "-o", type=Path, default=None, metavar="PRIORS.json",
                   help="also write the numbers as json (default: print only)")
    p.add_argument("--low-frequency-degree", type=int, default=None, metavar="N",
                   help="total degree of the per-image polynomial counted as a smooth, global error (default: 3)")
    p.add_argument("--reference-mesh", type=Path, default=None, metavar="MESH.ply",
                   help="measure the prior against this mesh's depth rendered into every view instead of sensor depth "
                        "(a reconstruction in the dataset's metric frame, e.g. casa extract-mesh of a MonoSDF run; "
                        "it was trained with the prior, so it tends to read the largest errors low)")


def run_priors(args: argparse.Namespace) -> int:
    """The depth prior's error against sensor depth after a per-image scale and shift, and how much of it is a
    smooth global bias (docstring of ``casa_plugin.evaluation.prior_error``)."""
    from casa_plugin.cli import CasaError
    from casa_plugin.dataset.validate import META_NAME, DataFormatError
    from casa_plugin.evaluation.prior_error import LOW_FREQUENCY_DEGREE, dataset_prior_depth_error
    from casa_plugin.fileio import atomic_write_json

    degree = LOW_FREQUENCY_DEGREE if args.low_frequency_degree is None else args.low_frequency_degree
    if not 0 <= degree <= 8:
        raise CasaError(f"--low-frequency-degree {degree}: must be in 0..8 (the default, 3, is a gently bent room)")
    try:
        summary = dataset_prior_depth_error(args.data, degree, reference_mesh=args.reference_mesh).as_dict()
    except (DataFormatError, ValueError, FileNotFoundError) as err:
        raise CasaError(str(err)) from None
    wrong = summary.pop("wrong_prior_share", None)
    summary["low_frequency_degree"] = degree
    summary["reference"] = "sensor depth" if args.reference_mesh is None else f"mesh {args.reference_mesh.name}"
    if wrong is not None:
        summary["wrong_prior_share"] = wrong
    print(f"casa report: depth prior vs {summary['reference']}, per-image scale and shift, {summary['images']} images, "
          f"{summary['pixels']} pixels of {args.data / META_NAME}")
    print(f"casa report: |error| median {summary['median_m'] * 100:.2f} cm, p90 {summary['p90_m'] * 100:.2f} cm, "
          f"rms {summary['rms_m'] * 100:.2f} cm")
    print(f"casa report: low-frequency share {summary['low_frequency_share']:.3f} (rms {summary['low_frequency_rms_m'] * 100:.2f} cm "
          f"in a degree-{degree} polynomial per image, {summary['local_rms_m'] * 100:.2f} cm local)"
          + (f"; wrong-prior pixels {wrong * 100:.1f} % (casa synth)" if wrong is not None else ""))
    if args.output is not None:
        atomic_write_json(args.output, summary)
        print(f"casa report: wrote {args.output}")
    return 0


register_report("priors", ReportKind(
    help="the depth prior's error against sensor depth after a per-image scale and shift: median, p90, smooth share",
    add_arguments=_priors_args, run=run_priors))
