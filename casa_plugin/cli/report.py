"""``casa report KIND``: diagnostic figures (matplotlib, Agg backend, no display needed).

Kinds are entries of :data:`REPORT_KINDS` (name -> :class:`ReportKind`); a new kind is one
more entry (``register_report``), each with its own arguments::

    casa report uncertainty --data DIR --image K --output fig.png   # RGB | U_sem | U_photo | U_total
    casa report annealing   --data DIR --output fig.png             # w_prior(tau) of Eq. saua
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


def _agg():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=150, bbox_inches="tight")
    print(f"casa report: wrote {path}")


# --------------------------------------------------------------------- uncertainty
def _uncertainty_args(p: argparse.ArgumentParser) -> None:
    _common(p)
    p.add_argument("--image", type=int, default=0, metavar="K", help="image index in meta_data.json (default: 0)")


def run_uncertainty(args: argparse.Namespace) -> int:
    """The paper's fusion figure: RGB, U_sem, U_photo, U_total = max(U_sem, U_photo)."""
    import numpy as np
    import torch

    from casa_plugin.cli import CasaError
    from casa_plugin.core.saua import fuse_uncertainty
    from casa_plugin.saua.inputs import load_rgb

    cache, rgbs = _load_cache(args)
    if not 0 <= args.image < len(rgbs):
        raise CasaError(f"--image {args.image} is out of range: the dataset has {len(rgbs)} images (0..{len(rgbs) - 1})")
    h, w = cache.u_sem.shape[1:]
    rgb = load_rgb(rgbs[args.image], (h, w))
    u_sem, u_photo = cache.u_sem[args.image], cache.u_photo[args.image]
    u_total = fuse_uncertainty(torch.from_numpy(u_sem), torch.from_numpy(u_photo), "both").numpy()
    plt = _agg()
    fig, axes = plt.subplots(1, 4, figsize=(16, 4.2 * h / w + 0.6))
    panels = [("(a) RGB", rgb), (r"(b) $\mathcal{U}_{sem}$", u_sem), (r"(c) $\mathcal{U}_{photo}$", u_photo),
              (r"(d) $\mathcal{U}_{total}=\max(\mathcal{U}_{sem},\mathcal{U}_{photo})$", u_total)]
    for ax, (title, img) in zip(axes, panels):
        if img.ndim == 3:
            ax.imshow(np.clip(img, 0, 1))
        else:
            im = ax.imshow(img, cmap="magma", vmin=0.0, vmax=1.0)
            fig.colorbar(im, ax=ax, fraction=0.046, pad=0.02)
            title += f"\nmean {img.mean():.3f}"
        ax.set_title(title, fontsize=10)
        ax.axis("off")
    fig.suptitle(f"{rgbs[args.image].name}  (kappa_0 = {cache.manifest['kappa_0']:.4g}, "
                 f"warp {cache.manifest['parameters']['warp']}, kappa {cache.manifest['parameters']['kappa']})",
                 fontsize=10)
    _save(fig, args.output)
    plt.close(fig)
    return 0


# ----------------------------------------------------------------------- annealing
def _annealing_args(p: argparse.ArgumentParser) -> None:
    # defaults resolved in run() from casa_plugin.core.saua (one source of truth; no torch import here)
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
    import numpy as np
    import torch

    from casa_plugin.core.saua import ETA, EPS, LAMBDA_BASE, fuse_uncertainty, prior_weight

    args.lambda_base = LAMBDA_BASE if args.lambda_base is None else args.lambda_base
    args.eta = ETA if args.eta is None else args.eta
    args.eps = EPS if args.eps is None else args.eps
    cache, _ = _load_cache(args)
    u_total = fuse_uncertainty(torch.from_numpy(cache.u_sem), torch.from_numpy(cache.u_photo), args.sources)
    lo, hi = np.percentile(u_total.numpy().ravel(), list(args.percentiles))
    taus = torch.linspace(0.0, 1.0, 501)
    plt = _agg()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for u, pct, colour, label in ((lo, args.percentiles[0], "tab:blue", "confident"),
                                  (hi, args.percentiles[1], "tab:red", "uncertain")):
        wgt = prior_weight(torch.full_like(taus, float(u)), taus, "annealing", lambda_base=args.lambda_base,
                           eta=args.eta, eps=args.eps)
        ax.plot(taus.numpy(), wgt.numpy(), color=colour, lw=2,
                label=rf"{label}: {pct:g}th pct. $\mathcal{{U}}_{{total}}$ = {u:.3f}")
        half = float(taus[int(torch.nonzero(wgt <= 0.5 * args.lambda_base)[0])]) if bool(
            (wgt <= 0.5 * args.lambda_base).any()) else float("nan")
        print(f"casa report: {label} pixel (U_total {pct:g}th percentile = {u:.4f}): w(0) = {float(wgt[0]):.4g}, "
              f"w(0.5) = {float(wgt[250]):.4g}, w(1) = {float(wgt[-1]):.4g}, halved at tau = {half:.3f}")
    ax.axhline(args.lambda_base, color="grey", ls=":", lw=1, label=r"$\lambda_{base}$")
    ax.set_xlabel(r"training progress $\tau$")
    ax.set_ylabel(r"$w_{prior}(\mathbf{r},\tau)$")
    ax.set_title(rf"SAUA curriculum (Eq. saua): $\eta$ = {args.eta:g}, $\epsilon$ = {args.eps:g}, "
                 f"sources = {args.sources}", fontsize=10)
    ax.set_xlim(0, 1)
    ax.set_ylim(0, args.lambda_base * 1.08)
    ax.legend(fontsize=8)
    ax.grid(alpha=0.3)
    _save(fig, args.output)
    plt.close(fig)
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
