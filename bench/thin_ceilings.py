"""The ceilings on thin parts, factor by factor: what limits them before any lever can.

    .venv/bin/python bench/thin_ceilings.py --out docs/results/ceilings \\
        room:160x120:data/room room:320x240:data/room-2x room:480x360:data/room-3x lounge:160x120:data/lounge ...

Each argument is SCENE:SETTING:DATASET, a ``casa synth`` dataset of that scene rendered at that resolution
(``casa synth --preset room --width 320`` for 2x). Measured now, the ``pixels`` factor: each thin part's width in
pixels in every training view that sees it (``casa_plugin.evaluation.thin_ceilings``), its median and the share
of part-views at least 2 px wide. Writes OUT/ceilings.csv (columns: scene, factor, setting, thin_recall,
thin_precision, fscore, seeds, median_px, share_resolved_2px, part_views; the score columns are empty for the
pixels factor, which trains nothing) and prints the table.
"""

from __future__ import annotations

import argparse
import csv
import sys
from pathlib import Path

from casa_plugin.evaluation.thin_ceilings import part_pixel_widths, pixel_summary

COLUMNS = ["scene", "factor", "setting", "thin_recall", "thin_precision", "fscore", "seeds", "median_px",
           "share_resolved_2px", "part_views"]


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("datasets", nargs="+", metavar="SCENE:SETTING:DATASET")
    parser.add_argument("--out", type=Path, required=True, help="folder for ceilings.csv")
    args = parser.parse_args(argv)
    rows = []
    for spec in args.datasets:
        try:
            scene, setting, folder = spec.split(":", 2)
        except ValueError:
            parser.error(f"expected SCENE:SETTING:DATASET, got {spec!r}")
        summary = pixel_summary(part_pixel_widths(Path(folder)))
        rows.append({"scene": scene, "factor": "pixels", "setting": setting, "thin_recall": "", "thin_precision": "",
                     "fscore": "", "seeds": "", "median_px": f"{summary['median_px']:.2f}",
                     "share_resolved_2px": f"{summary['share_resolved']:.3f}", "part_views": summary["part_views"]})
        print(f"{scene:10s} pixels {setting:10s} median {summary['median_px']:.2f} px, "
              f"{100 * summary['share_resolved']:.0f} % of {summary['part_views']} part-views >= 2 px", flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    with (args.out / "ceilings.csv").open("w", newline="") as handle:
        writer = csv.DictWriter(handle, fieldnames=COLUMNS)
        writer.writeheader()
        writer.writerows(rows)
    print(f"thin_ceilings: wrote {args.out / 'ceilings.csv'}", flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
