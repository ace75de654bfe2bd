"""`casa report run`: the page of a real tiny run, read as a file and in a real browser.

The module's fixture makes the run the way a user does (``casa synth``, ``casa precompute``, ``casa ablate``
of one components row for 20 iterations, run in this process) and writes its page with a reference row.
Test 1 reads the HTML; test 2 opens it in headless Chromium over the DevTools protocol (``tests/cdp.py``):
the 3D views draw (WebGL), nothing is logged as an error, every image loads, nothing but the file itself
and its data: URIs is requested, and a full-page screenshot lands next to the page (``report.png``).
"""

from __future__ import annotations

import html
import json
import re
from html.parser import HTMLParser

import numpy as np
import pytest

import cdp

ROW = "Baseline (static threshold)"
#: a CPU-sized training: few rays and samples, no evaluation images
FAST = ["--pipeline.datamanager.train-num-rays-per-batch", "64", "--pipeline.model.num-samples", "8",
        "--pipeline.model.num-samples-importance", "8", "--steps-per-eval-image", "100000",
        "--steps-per-eval-batch", "100000"]
REFERENCE = "MonoSDF (uniform)"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """(page, row folder, reference json) of a 20-iteration ablation row with an F curve (--curve-every 10)."""
    from test_ablation import run_in_this_process

    from casa_plugin.cli import main as casa_main
    from casa_plugin.experiments import ablation

    root = tmp_path_factory.mktemp("run_page")
    data, out = root / "scene", root / "ablation"
    assert casa_main(["synth", "--preset", "tiny", "--output", str(data)]) == 0
    assert casa_main(["precompute", "--data", str(data), "--kappa", "synthetic"]) == 0
    with pytest.MonkeyPatch.context() as patch:  # train, mesh and evaluate in this process (no interpreter starts)
        patch.setattr(ablation, "_run", run_in_this_process)
        assert casa_main(["ablate", "--table", "components", "--row", ROW, "--data", str(data),
                          "--max-num-iterations", "20", "--resolution", "32", "--curve-every", "10",
                          "--output", str(out), "--", *FAST]) == 0
    row = next((out / "runs" / "components").glob("*/seed0"))
    assert json.loads((row / "status.json").read_text())["state"] == "finished"
    reference = root / "reference.json"  # a second row to compare with: the same scores, a better F-score
    result = json.loads((row / "metrics.json").read_text())
    result["metrics"] = dict(result["metrics"], fscore=result["metrics"]["fscore"] + 0.1, acc=0.02)
    reference.write_text(json.dumps(result))
    assert casa_main(["report", "run", str(row), "--reference", str(reference), "--reference-name", REFERENCE,
                      "--sharpness-resolution", "32"]) == 0
    return row / "report.html", row, reference


class _Page(HTMLParser):
    """The tags' attributes, the sections, and the metrics table's cells of a page."""

    def __init__(self, text: str) -> None:
        super().__init__()
        self.attributes, self.sections, self.cells, self._row = [], [], {}, None
        self.feed(text)

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        self.attributes += [(tag, k, v or "") for k, v in attrs.items()]
        if tag == "section":
            self.sections.append((attrs["id"], attrs["data-state"]))
        if tag == "tr" and "data-row" in attrs:
            self._row = self.cells.setdefault(attrs["data-row"], {})
        if tag == "td" and "data-key" in attrs and self._row is not None:
            self._row[attrs["data-key"]] = float(attrs["data-value"]) if attrs["data-value"] else None


def test_the_page_is_one_file_with_every_section(run):
    from casa_plugin.experiments.run_page import SECTIONS

    page, row, reference = run
    text = page.read_text()
    parsed = _Page(text)
    # one file: every resource is inline (data: URIs, plotly.js in a <script>), nothing on the network
    for tag, name, value in parsed.attributes:
        if name in ("src", "href"):
            assert not re.match(r"\s*(https?:)?//", value), f"<{tag} {name}={value[:80]}>"
            assert value.startswith("data:image/png;base64,") or value.startswith("#"), f"<{tag} {name}={value[:80]}>"
    assert not any(tag in ("link", "iframe") for tag, _, _ in parsed.attributes)
    assert "Plotly.newPlot" in text and 'id="view3d-pred"' in text and 'id="view3d-gt"' in text
    # the sections in order, each shown or replaced by its note
    assert [key for key, _ in parsed.sections] == list(SECTIONS)
    states = dict(parsed.sections)
    for key in SECTIONS[:-1]:  # the run has everything but CALADT (the Baseline row: lambda_H = 0)
        assert states[key] == "shown", key
    assert states["sharpness"] == "left-out" and "no CALADT modulation" in text
    # the table's numbers are metrics.json's, saua_mass.json's and the reference's
    result = json.loads((row / "metrics.json").read_text())
    mass = json.loads(next(row.glob("run/*/run/saua_mass.json")).read_text())
    expected = {k: result["metrics"][k] for k in ("acc", "comp", "prec", "recall", "fscore")}
    expected.update({f"fscore_{k}": v["fscore"] for k, v in result["regions"].items()})
    expected.update(thin_recall=result["parts"]["thin"]["recall"], thin_prec=result["parts"]["thin"]["prec"],
                    prior_mass=mass["prior_mass"])
    assert parsed.cells["run"] == expected
    ref = json.loads(reference.read_text())["metrics"]
    assert parsed.cells["reference"]["fscore"] == ref["fscore"] and parsed.cells["reference"]["acc"] == 0.02
    assert "difference" in parsed.cells and REFERENCE in text
    # the command as typed (the row's recipe named) first, the every-flag reproducing command folded below it
    command = json.loads(next(row.glob("run/*/run/casa_command.json")).read_text())
    assert command["typed"].startswith("casa train --method casa-sdf --recipe cpu --data ")
    assert "--max-num-iterations 20" in command["typed"]
    typed_at, folded_at = text.find(html.escape(command["typed"])), text.find('<details class="every-flag">')
    assert 0 < typed_at < folded_at < text.find("casa train --method casa-sdf --recipe paper")
    assert page.stat().st_size < 12e6


def test_a_run_folder_needs_its_mesh_and_metrics(run, tmp_path, capsys):
    """A nerfstudio run folder takes --mesh and --metrics; without them it is refused naming the command."""
    from casa_plugin.cli import main as casa_main

    _, row, _ = run
    ns_run = next(row.glob("run/*/run"))
    assert casa_main(["report", "run", str(ns_run), "--output", str(tmp_path / "x.html")]) == 2
    assert "casa extract-mesh --load-config" in capsys.readouterr().err
    assert casa_main(["report", "run", str(ns_run), "--mesh", str(row / "mesh.ply"),
                      "--output", str(tmp_path / "x.html")]) == 2
    assert "casa eval --mesh" in capsys.readouterr().err
    empty_row = tmp_path / "row"
    (empty_row / "run").mkdir(parents=True)
    assert casa_main(["report", "run", str(empty_row)]) == 2
    assert "no nerfstudio run folder" in capsys.readouterr().err
    page = tmp_path / "ns-run.html"
    assert casa_main(["report", "run", str(ns_run), "--mesh", str(row / "mesh.ply"), "--metrics",
                      str(row / "metrics.json"), "--no-sharpness", "--output", str(page)]) == 0
    parsed = _Page(page.read_text())
    assert dict(parsed.sections)["sharpness"] == "left-out" and dict(parsed.sections)["curve"] == "left-out"


def test_the_3d_view_simplifies_large_meshes_deterministically():
    """Vertex clustering: at most the faces asked for, the same result twice, values averaged per cluster."""
    from casa_plugin.experiments.figures import cluster_decimate

    n = 200  # a 2 m x 2 m plane of 2 x 199^2 faces, its value its x
    x, y = np.meshgrid(np.linspace(0, 2, n), np.linspace(0, 2, n), indexing="ij")
    vertices = np.stack([x.ravel(), y.ravel(), np.zeros(n * n)], axis=1)
    index = np.arange(n * n).reshape(n, n)
    quads = np.stack([index[:-1, :-1], index[1:, :-1], index[1:, 1:], index[:-1, 1:]], axis=-1).reshape(-1, 4)
    faces = np.concatenate([quads[:, [0, 1, 2]], quads[:, [0, 2, 3]]])
    v, f, values = cluster_decimate(vertices, faces, vertices[:, 0], 10_000)
    assert 5_000 < len(f) <= 10_000 and f.max() == len(v) - 1
    assert np.allclose(values, v[:, 0])  # a linear value averages to its value at the merged vertex
    again = cluster_decimate(vertices, faces, vertices[:, 0], 10_000)
    assert np.array_equal(again[1], f) and np.array_equal(again[0], v)
    assert cluster_decimate(vertices, faces, vertices[:, 0], len(faces))[1] is faces


@pytest.mark.skipif(not cdp.CHROMIUM.is_file(), reason="Debian's chromium is not installed: apt-get install chromium")
def test_the_page_in_a_real_browser(run):
    from PIL import Image

    page, _, _ = run
    with cdp.Chromium.launch() as browser:
        tab = browser.new_page(width=1100, height=900)
        tab.navigate(page.resolve().as_uri())
        # (a) both 3D views drew with WebGL: a canvas each, no "WebGL is not supported" text, and pixels
        tab.wait_for("[...document.querySelectorAll('.js-plotly-plot')].filter(d => d._fullLayout && "
                     "d.querySelector('canvas')).length === 2", timeout=60)
        tab.evaluate("new Promise(done => requestAnimationFrame(() => requestAnimationFrame(done)))")
        assert "WebGL" not in tab.evaluate("[...document.querySelectorAll('.js-plotly-plot')].map(d => d.innerText)"
                                           ".join(' ')")
        for name in ("view3d-pred", "view3d-gt"):
            tab.evaluate(f"document.getElementById('{name}').scrollIntoView()")
            box = tab.evaluate(f"(() => {{ const r = document.getElementById('{name}').getBoundingClientRect(); "
                               "return {x: scrollX + r.x + r.width * 0.2, y: scrollY + r.y + r.height * 0.15, "
                               "width: r.width * 0.6, height: r.height * 0.7}; })()")  # the middle, in page pixels
            shot = tab.screenshot(page.with_name(f"{name}.png"), full_page=False, clip=box)
            pixels = np.asarray(Image.open(shot).convert("RGB")).reshape(-1, 3)
            drawn = np.mean(np.any(pixels < 235, axis=1))  # the mesh, on the white background
            assert drawn > 0.05 and len(np.unique(pixels, axis=0)) > 20, f"{name}: the 3D view is blank"
            shot.unlink()
        # (b) no console error, (c) every image loaded, (d) no request but the page and its data: URIs
        assert tab.errors() == []
        assert tab.evaluate("[...document.images].every(i => i.complete && i.naturalWidth > 0)")
        assert tab.evaluate("document.images.length") >= 7
        others = [url for url in tab.requests() if not (url.startswith("data:") or url == page.resolve().as_uri())]
        assert others == []
        tab.evaluate("window.scrollTo(0, 0)")
        shot = tab.screenshot(page.with_name("report.png"), full_page=True)
    width, height = Image.open(shot).size
    assert width == 1100 and height > 3000
