"""The package's import rule, read from the source (ast; nothing is imported): imports go downwards.

    cli            may import everything; nothing imports cli
    experiments    recipes, ablation tables, the train/extract/evaluate stages
    ns             nerfstudio subclasses and method configs
    evaluation     protocols, culling, regions, error maps
    saua           SAUA cache, kappa sources, pre-computation
    synth, omnidata, angmf
    dataset        the sdfstudio layout on disk (no nerfstudio)
    geometry       frames, cameras, meshes, rasterisation, TSDF
    core           pure tensor math
    fileio         atomic writes and hashes (standard library and numpy only)
    exit_codes     the exit-status table (standard library only)
    run_folder     a training's run folder: its names, holds-a-run, replacing one (standard library only)

Every import is checked, also those inside functions, and no two modules import each other, directly or
through others (a circle a function-local import hides is a circle too). ``ALLOWED_EXCEPTIONS`` lists the imports
that still break the rule, each by (importing module, imported module): it may only shrink.
The benchmarks (``bench/``) use the package's API and never the command line's modules.
"""

from __future__ import annotations

import ast
from pathlib import Path
from typing import Dict, Iterator, List, Optional, Set, Tuple

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = "casa_plugin"

_BELOW_NS = {"core", "geometry", "dataset", "saua", "angmf", "fileio", "exit_codes", "run_folder"}
#: layer -> the layers its modules may import (its own included)
MAY_IMPORT: Dict[str, Set[str]] = {
    "exit_codes": set(),
    "run_folder": set(),
    "fileio": set(),
    "core": {"core"},
    "geometry": {"core", "geometry"},
    "dataset": {"core", "geometry", "dataset", "fileio"},
    "angmf": {"core", "angmf"},
    "omnidata": {"core", "geometry", "dataset", "fileio", "omnidata"},
    "synth": {"core", "geometry", "dataset", "fileio", "synth"},
    "saua": {"core", "geometry", "dataset", "angmf", "fileio", "saua"},
    "evaluation": {"core", "geometry", "dataset", "fileio", "evaluation"},
    "ns": _BELOW_NS | {"ns"},
    "experiments": _BELOW_NS | {"ns", "evaluation", "synth", "omnidata", "experiments"},
    "cli": {"fileio", "exit_codes", "run_folder", "core", "geometry", "dataset", "angmf", "omnidata", "synth", "saua",
            "evaluation", "ns", "experiments", "cli", "package"},
    "package": set(),
    "bench": {"fileio", "exit_codes", "run_folder", "core", "geometry", "dataset", "angmf", "omnidata", "synth", "saua",
              "evaluation", "ns", "experiments", "package"},
}
#: modules outside a layer folder -> their layer
TOP_LEVEL = {"casa_plugin": "package", "casa_plugin.fileio": "fileio", "casa_plugin.exit_codes": "exit_codes",
             "casa_plugin.run_folder": "run_folder"}

#: (importer, imported) pairs that still break the rule; remove a line when its import is fixed
ALLOWED_EXCEPTIONS: Set[Tuple[str, str]] = set()


def layer_of(module: str) -> Optional[str]:
    """The layer of a module of the package (None outside it)."""
    if module in TOP_LEVEL:
        return TOP_LEVEL[module]
    parts = module.split(".")
    if parts[0] != PACKAGE:
        return None
    if len(parts) >= 2 and parts[1] in MAY_IMPORT:
        return parts[1]
    raise AssertionError(f"{module} is in no layer: put it in a layer folder or name it in TOP_LEVEL")


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def imports_of(source: str, module: str, is_package: bool = False) -> Iterator[Tuple[str, int]]:
    """(imported module, line) of every import statement of a module's source, relative imports resolved."""
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            for alias in node.names:
                yield alias.name, node.lineno
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - node.level + 1]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            yield target, node.lineno
            for alias in node.names:  # `from casa_plugin import fileio` imports a module
                yield f"{target}.{alias.name}", node.lineno


def _package_module(target: str) -> Optional[str]:
    """``casa_plugin.core.saua.X`` -> the importable module ``casa_plugin.core.saua`` (as far as files exist)."""
    if not (target == PACKAGE or target.startswith(PACKAGE + ".")):
        return None
    parts = target.split(".")
    for n in range(len(parts), 0, -1):
        candidate = ROOT.joinpath(*parts[:n])
        if candidate.with_suffix(".py").is_file() or (candidate / "__init__.py").is_file():
            return ".".join(parts[:n])
    return target


def violations(files, importer_layer=None):
    found = set()
    for path in files:
        module = module_name(path)
        layer = importer_layer or layer_of(module)
        for target, line in imports_of(path.read_text(), module, path.name == "__init__.py"):
            imported = _package_module(target)
            if imported is None or imported == PACKAGE:  # the root package imports nothing
                continue
            other = layer_of(imported)
            if other not in MAY_IMPORT[layer]:
                found.add((module, imported, f"{path.relative_to(ROOT)}:{line}"))
    return found


def test_package_imports_go_downwards():
    files = sorted((ROOT / PACKAGE).rglob("*.py"))
    found = violations(files)
    unexpected = sorted(f"{where}: {a} ({layer_of(a)}) imports {b} ({layer_of(b)})"
                        for a, b, where in found if (a, b) not in ALLOWED_EXCEPTIONS)
    assert not unexpected, "imports against the layer rule:\n" + "\n".join(unexpected)
    stale = sorted(ALLOWED_EXCEPTIONS - {(a, b) for a, b, _ in found})
    assert not stale, f"fixed, remove from ALLOWED_EXCEPTIONS: {stale}"


def import_graph(files) -> Dict[str, Set[str]]:
    """module -> the package's modules it imports (function-local imports included). An import of one of the
    module's own parent packages is left out: Python has initialised those before the module runs."""
    graph: Dict[str, Set[str]] = {}
    for path in files:
        module = module_name(path)
        for target, _ in imports_of(path.read_text(), module, path.name == "__init__.py"):
            imported = _package_module(target)
            if imported is None or imported == module or module.startswith(imported + "."):
                continue
            graph.setdefault(module, set()).add(imported)
    return graph


def import_circles(graph: Dict[str, Set[str]]) -> List[List[str]]:
    """The circles of an import graph: each strongly connected component of more than one module, sorted."""
    order: Dict[str, int] = {}
    low: Dict[str, int] = {}
    stack: List[str] = []
    on_stack: Set[str] = set()
    circles: List[List[str]] = []

    def visit(v: str) -> None:  # Tarjan's algorithm
        order[v] = low[v] = len(order)
        stack.append(v)
        on_stack.add(v)
        for w in sorted(graph.get(v, ())):
            if w not in order:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], order[w])
        if low[v] == order[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                circles.append(sorted(component))

    for v in sorted(graph):
        if v not in order:
            visit(v)
    return sorted(circles)


def test_no_import_circles():
    circles = import_circles(import_graph(sorted((ROOT / PACKAGE).rglob("*.py"))))
    assert not circles, "modules that import each other (move the shared names down):\n" + "\n".join(
        " <-> ".join(c) for c in circles)


def test_the_circle_finder_sees_a_circle_through_a_function_local_import(tmp_path):
    graph = {"casa_plugin.a": {"casa_plugin.b"}, "casa_plugin.b": {"casa_plugin.c"}, "casa_plugin.c": {"casa_plugin.a"},
             "casa_plugin.d": {"casa_plugin.a"}}
    assert import_circles(graph) == [["casa_plugin.a", "casa_plugin.b", "casa_plugin.c"]]
    source = "def f():\n    from casa_plugin.core.probe_b import g\n"
    assert ("casa_plugin.core.probe_b", 2) in set(imports_of(source, "casa_plugin.core.probe_a"))


#: third-party packages only some layers may import: nerfstudio (the host) and matplotlib (figures)
HOST_LAYERS = {"ns", "experiments", "cli"}
FIGURE_LAYERS = {"evaluation", "ns", "experiments", "cli"}


def test_the_host_and_figures_stay_in_their_layers():
    """nerfstudio only in ns/ (and the layers above it), matplotlib only where figures are drawn: core,
    geometry, dataset, saua and the rest read and compute without either."""
    wrong = []
    for path in sorted((ROOT / PACKAGE).rglob("*.py")):
        module = module_name(path)
        layer = layer_of(module)
        for target, line in imports_of(path.read_text(), module, path.name == "__init__.py"):
            top = target.split(".")[0]
            if (top == "nerfstudio" and layer not in HOST_LAYERS) or (top == "matplotlib" and layer not in FIGURE_LAYERS):
                wrong.append(f"{path.relative_to(ROOT)}:{line}: {module} ({layer}) imports {top}")
    assert not wrong, "\n".join(sorted(set(wrong)))


def test_light_modules_import_without_torch_or_the_host():
    """The package root, the dataset layer, the SAUA cache and the geometry types load without torch or
    nerfstudio (nerfstudio imports every plugin's entry points on every ns-train call)."""
    import subprocess
    import sys

    code = ("import sys, casa_plugin, casa_plugin.dataset.frames, casa_plugin.saua, casa_plugin.geometry.camera, "
            "casa_plugin.evaluation.run, casa_plugin.fileio, casa_plugin.experiments.stages; "
            "print(sorted(m for m in ('torch', 'nerfstudio', 'matplotlib') if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "[]", out


def test_bench_never_imports_the_command_line_modules():
    files = sorted((ROOT / "bench").glob("*.py"))
    found = violations(files, importer_layer="bench")
    unexpected = sorted(f"{where}: imports {b}" for a, b, where in found if (a, b) not in BENCH_EXCEPTIONS)
    assert not unexpected, "bench scripts importing the CLI:\n" + "\n".join(unexpected)
    stale = sorted(BENCH_EXCEPTIONS - {(a, b) for a, b, _ in found})
    assert not stale, f"fixed, remove from BENCH_EXCEPTIONS: {stale}"


#: bench scripts that still import the CLI's modules (the train stage is ``casa_plugin.experiments.stages``)
BENCH_EXCEPTIONS: Set[Tuple[str, str]] = {
    # the GPU check dry-runs the `casa` commands it will run: it checks the command line itself
    ("bench.gpu_check", "casa_plugin.cli"),
    # the device audit runs `casa train` and `casa extract-mesh` in its own process, under its torch function mode:
    # what it audits is the command users run
    ("bench.device_audit", "casa_plugin.cli"),
}


def test_the_rule_sees_function_level_and_relative_imports():
    """The checker itself: an import inside a function and a relative one are found."""
    source = "from . import sibling\n\n\ndef f():\n    from casa_plugin.cli import main\n"
    found = set(imports_of(source, "casa_plugin.core.probe"))
    assert ("casa_plugin.core.sibling", 1) in found and ("casa_plugin.cli", 5) in found
    assert layer_of(_package_module("casa_plugin.cli.train.build_config")) == "cli"


def test_every_package_folder_is_in_the_wheel():
    """pyproject.toml lists packages by name: a new layer folder missing there would be left out of a wheel."""
    import tomllib

    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    folders = {module_name(p) for p in (ROOT / PACKAGE).rglob("__init__.py")}
    assert folders <= listed, f"not in pyproject.toml's packages: {sorted(folders - listed)}"
