"""The pixel ceiling of thin parts: a rod's pinhole width by hand, the inscribed width of rasterised stripes, and
the widths of a synthetic scene's thin parts growing with the image's resolution."""

from __future__ import annotations

import math

import numpy as np
import pytest

from casa_plugin.evaluation.thin_ceilings import part_pixel_widths, pixel_summary, rod_pixel_width, stripe_width_px


def test_a_rods_pixel_width_by_hand():
    fx = 80.0 / math.tan(math.radians(42.5))  # 160 px over an 85 degree field of view
    assert fx == pytest.approx(87.30, abs=0.01)
    assert rod_pixel_width(0.02, 2.0, fx) == pytest.approx(0.873, abs=0.001)  # a 2 cm pole 2 m away: under a pixel
    assert rod_pixel_width(0.024, 1.0, 460.0) == pytest.approx(11.04)  # ScanNet-like fx 460, a leg 1 m away
    with pytest.raises(ValueError):
        rod_pixel_width(0.02, 0.0, fx)


@pytest.mark.parametrize("width", [1, 2, 3, 5])
def test_a_stripes_inscribed_width(width):
    mask = np.zeros((40, 40), dtype=bool)
    mask[5:35, 10:10 + width] = True
    assert stripe_width_px(mask) == pytest.approx(width, rel=0.1)  # the skeleton's ends aside
    assert stripe_width_px(np.zeros((4, 4), dtype=bool)) == 0.0


def test_thin_parts_widen_with_the_resolution(tmp_path):
    from casa_plugin.cli import main

    widths = {}
    for width in (32, 96):
        data = tmp_path / f"w{width}"
        assert main(["synth", "--preset", "tiny", "--output", str(data), "--width", str(width)]) == 0
        widths[width] = pixel_summary(part_pixel_widths(data))
    assert widths[32]["part_views"] > 0
    assert widths[96]["median_px"] > 2 * widths[32]["median_px"] - 1
    assert widths[96]["share_resolved"] >= widths[32]["share_resolved"]
