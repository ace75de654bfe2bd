"""The SDF gradient's candidates for a faster CPU step, against the analytic gradient, interleaved in one process.

    .venv/bin/python bench/gradient_candidates.py [--data DIR] [--configs cpu] [--iters 20] [--warmup 3]
        [--candidates central,tetrahedral] [--epsilon E]

The training step's largest cost on CPU is the backward through the SDF gradient (the eikonal term,
the NeuS alpha's cos(view, normal) and the normal prior all differentiate it: a second-order pass).
Numerical gradients, as Neuralangelo takes them for hash grids, replace it by first-order passes
through more SDF evaluations:

* ``central``: grad_i f(x) = (f(x + eps e_i) - f(x - eps e_i)) / (2 eps), 6 evaluations besides f(x);
* ``tetrahedral``: grad f(x) = sum_k v_k f(x + eps v_k) / (4 eps) over the 4 vertices v_k of a
  tetrahedron ((1,-1,-1), (-1,-1,1), (-1,1,-1), (1,1,1)): 4 evaluations besides f(x).

eps defaults to the finest hash-grid cell in field units (4 / max_res: the grid spans [-2, 2] after the
contraction), Neuralangelo's final step. Each candidate is casa-monosdf with the field's
``geometry_and_gradient`` replaced (nothing else: the same sampler, losses, batches and seeds); all are
built in ONE process and stepped in turn, so machine noise hits them alike. Printed per variant: mean s/it
and samples/s over the iterations after warm-up; the last line is ``speedup_<candidate>=X ...``, each
candidate's samples/s over the analytic gradient's (> 1: faster). A candidate faster than the analytic
gradient would next need its F measured (bench/fscore_check.py); none is a training option.
"""

from __future__ import annotations

import argparse
import statistics
from typing import Callable, Dict, Tuple

from casa_plugin.experiments.benchmarks import add_timing_arguments, interleaved_steps, machine, room_data
from iteration_cost import CONFIGS, build_harness, samples_per_step  # a sibling script (bench/ on sys.path)

CANDIDATES = ("central", "tetrahedral")


def offsets(candidate: str):
    """The candidate's evaluation offsets (K,3) (unit steps, scaled by eps) and the (3,K) matrix that maps the K
    SDF values to the gradient times eps."""
    import torch

    if candidate == "central":
        steps = torch.cat([torch.eye(3), -torch.eye(3)])
        weights = torch.cat([torch.eye(3), -torch.eye(3)], dim=1) / 2.0
    elif candidate == "tetrahedral":
        steps = torch.tensor([[1.0, -1.0, -1.0], [-1.0, -1.0, 1.0], [-1.0, 1.0, -1.0], [1.0, 1.0, 1.0]])
        weights = steps.T / 4.0
    else:
        raise ValueError(f"unknown candidate {candidate!r} (expected one of {', '.join(CANDIDATES)})")
    return steps, weights


def numerical_gradient(field, candidate: str, epsilon: float) -> Callable:
    """A replacement of ``field.geometry_and_gradient``: the geometry at x and the candidate's numerical SDF
    gradient, both differentiable to first order (one evaluation of the geometry network for all points)."""
    import torch

    steps, weights = offsets(candidate)

    def geometry_and_gradient(inputs) -> Tuple:
        x = inputs.detach()
        n = x.shape[0]
        s, w = steps.to(x), weights.to(x)
        points = torch.cat([x] + [x + epsilon * step for step in s], dim=0)
        with torch.enable_grad():
            hidden_all = field.forward_geonetwork(points)
        hidden = hidden_all[:n]
        values = hidden_all[n:, 0].view(len(s), n)  # (K, n)
        gradient = (w @ values).T / epsilon  # (n, 3)
        return hidden, gradient

    return geometry_and_gradient


def agreement(field, candidate: str, epsilon: float, count: int = 2048) -> float:
    """Median angle (degrees) between the candidate's and the analytic SDF gradient at ``count`` random points of
    [-1, 1]^3: the candidate computes a gradient, not something else."""
    import torch

    x = torch.rand(count, 3, generator=torch.Generator().manual_seed(0)) * 2 - 1
    x = x.to(next(field.parameters()).device)
    _, exact = field.geometry_and_gradient(x)
    _, approx = numerical_gradient(field, candidate, epsilon)(x)
    cos = torch.nn.functional.cosine_similarity(exact.detach(), approx.detach(), dim=-1).clamp(-1, 1)
    return float(torch.rad2deg(torch.acos(cos)).median())


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    add_timing_arguments(parser, configs="cpu")
    parser.add_argument("--candidates", default=",".join(CANDIDATES))
    parser.add_argument("--epsilon", type=float, default=None, help="finite-difference step in field units")
    args = parser.parse_args()
    import torch

    device = args.device or ("cuda" if torch.cuda.is_available() else "cpu")
    data = room_data(args.data)
    candidates = [c for c in args.candidates.split(",") if c]
    for c in candidates:
        offsets(c)  # an unknown name fails before any build
    print(f"machine: {machine()}  device: {device}  torch threads: {torch.get_num_threads()}")
    line = ""
    for name in args.configs.split(","):
        if name not in CONFIGS:
            parser.error(f"unknown configuration {name!r}")
        harnesses: Dict[str, object] = {}
        config = None
        for variant in ["analytic"] + candidates:
            config, harness = build_harness(name, str(data), device)
            field = harness.pipeline.model.field
            eps = args.epsilon if args.epsilon is not None else 4.0 / field.config.max_res
            if variant != "analytic":
                print(f"{variant}: median angle to the analytic gradient on the untrained field "
                      f"{agreement(field, variant, eps):.2f} degrees (eps {eps:g})")
                field.geometry_and_gradient = numerical_gradient(field, variant, eps)
            harnesses[variant] = harness
        times, _ = interleaved_steps(harnesses, args.iters, args.warmup, device)
        samples = samples_per_step(config)
        rates = {v: samples / statistics.fmean(t) for v, t in times.items()}
        for variant, t in times.items():
            print(f"{name:8s} {variant:12s} {statistics.fmean(t):.4f} s/it (median {statistics.median(t):.4f})  "
                  f"{rates[variant]:.0f} samples/s" + ("" if variant == "analytic" else f"  eps {eps:g}"), flush=True)
        line = " ".join(f"speedup_{c}={rates[c] / rates['analytic']:.3f}" for c in candidates)
    print(line)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
