"""The house's layers, checked from every module's imports (lazy ones too, read by AST).

The map below is docs/design.md's "Layers", top floor first. A module may import its own
layer and the layers its entry names; nothing may form an import circle (lazy imports
count: a circle that only works because one side imports late is still a circle); no
module imports another module's private (``_name``) helpers; third-party engines stay in
their rooms (bpy only in blender_scenes, torch only in train/eval, Ray only in the gen
pipeline). ``test_the_checker_refuses_*`` shows that each kind of arrow this layout
removed would fail here.
"""
from __future__ import annotations

import ast

import pytest
from conftest import ROOT

PACKAGES = ("procam", "gen", "train", "eval", "blender_scenes")

LAYERS = {
    "procam": {"eval", "train", "gen.sim2real", "gen", "blender_scenes", "gen.core"},  # the face: the CLI
    "eval": {"train", "gen.sim2real", "gen", "gen.core"},  # closed loop, baselines, gap metrics
    "train": {"gen.core"},  # never the generation pipeline, never Blender
    "gen.sim2real": {"gen", "gen.core"},  # captures, twins, the pseudo-real proxy
    "gen": {"blender_scenes", "gen.core"},  # the generation pipeline
    "blender_scenes": {"gen.core"},  # the only bpy
    "gen.core": set(),  # pure: numpy, OpenCV, OpenEXR
}
"""Layer -> the layers it may import (besides itself)."""

MODULE_RULES = {("train.predict", "train.loop"): "inference must not import the training loop"}
"""Arrows forbidden inside a layer: (importer, imported) -> why."""

ENGINES = {"bpy": {"blender_scenes"}, "torch": {"train", "eval"}, "torchvision": {"train", "eval"},
           "ray": {"gen"}}
"""Third-party engine -> the layers that may import it."""


def layer_of(module: str) -> str:
    """The layer of a dotted module name: the longest LAYERS key it starts with."""
    best = ""
    for name in LAYERS:
        if (module == name or module.startswith(name + ".")) and len(name) > len(best):
            best = name
    return best


def _modules() -> dict[str, ast.Module]:
    out = {}
    for pkg in PACKAGES:
        for p in sorted((ROOT / pkg).rglob("*.py")):
            rel = p.relative_to(ROOT).with_suffix("")
            parts = list(rel.parts)
            if parts[-1] == "__init__":
                parts = parts[:-1]
            out[".".join(parts)] = (ast.parse(p.read_text(), str(p)), p.name == "__init__.py")
    return out


def imports_of(module: str, tree: ast.Module, is_pkg: bool, known: set[str]) -> list[tuple[str, str]]:
    """(imported module, name or "") for every import statement anywhere in ``tree``."""
    out = []
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            out += [(a.name, "") for a in n.names]
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                base = module.split(".") if is_pkg else module.split(".")[:-1]
                base = base[: len(base) - (n.level - 1)]
                mod = ".".join(base + ([n.module] if n.module else []))
            else:
                mod = n.module
            for a in n.names:
                sub = f"{mod}.{a.name}"
                out.append((sub, "") if sub in known else (mod, a.name))
    return out


def graph() -> dict[str, list[tuple[str, str]]]:
    mods = _modules()
    known = set(mods)
    return {m: imports_of(m, t, pkg, known) for m, (t, pkg) in mods.items()}


def violations(g: dict[str, list[tuple[str, str]]]) -> list[str]:
    """Every arrow of import graph ``g`` that the map forbids, and every circle."""
    out = []
    first = {m.split(".")[0] for m in g} | set(PACKAGES)
    edges = {}
    for m, targets in g.items():
        src = layer_of(m)
        for t, name in targets:
            top = t.split(".")[0]
            if top in ENGINES and src not in ENGINES[top]:
                out.append(f"{m} -> {t}: {top} is not allowed in layer {src}")
            if top not in first:
                continue
            dst = layer_of(t)
            if dst != src and dst not in LAYERS.get(src, set()):
                out.append(f"{m} -> {t}: layer {src} may not import layer {dst}")
            if (m, t) in MODULE_RULES:
                out.append(f"{m} -> {t}: {MODULE_RULES[(m, t)]}")
            if name.startswith("_") and not name.startswith("__") and t != m:
                out.append(f"{m} -> {t}.{name}: a private helper of another module")
            if t in g and t != m:
                edges.setdefault(m, set()).add(t)
    out += [f"import circle: {' -> '.join(c)}" for c in circles(edges)]
    return out


def circles(edges: dict[str, set[str]]) -> list[list[str]]:
    """The strongly connected components of more than one module (Tarjan), each as a path."""
    index, low, stack, on, comps = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(edges.get(v, ())):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1:
                comps.append(sorted(comp) + [sorted(comp)[0]])

    for v in sorted(edges):
        if v not in index:
            visit(v)
    return comps


def test_every_module_keeps_to_the_layer_map():
    g = graph()
    assert {layer_of(m) for m in g} <= set(LAYERS), "a module outside every layer"
    assert violations(g) == []


# Each arrow that the restructuring removed, put back into today's graph: the checker must
# refuse every one (so the test above is not vacuous).
REMOVED_ARROWS = [
    ("gen.commands", "train.loop", "", "layer gen may not import layer train"),  # the CLI on the ground floor
    ("gen.commands", "eval.closed_loop", "", "layer gen may not import layer eval"),
    ("train.commands", "procam.cli", "", "layer train may not import layer procam"),  # train borrowing the parser
    ("train.data", "gen.dataset", "", "layer train may not import layer gen"),  # train reaching the pipeline
    ("train.predict", "eval.policies", "", "layer train may not import layer eval"),
    ("train.predict", "train.loop", "", "inference must not import the training loop"),
    ("gen.core.transport", "gen.randomize", "", "layer gen.core may not import layer gen"),
    ("eval.gap", "eval.report", "_b64", "a private helper of another module"),
    ("gen.config", "gen.core.spec", "_positive", "a private helper of another module"),
    ("gen.core.geometry", "torch", "", "torch is not allowed in layer gen.core"),
    ("train.model", "bpy", "", "bpy is not allowed in layer train"),
]


@pytest.mark.parametrize("src,dst,name,why", REMOVED_ARROWS)
def test_the_checker_refuses_each_removed_arrow(src, dst, name, why):
    g = graph()
    assert src in g
    g[src] = g[src] + [(dst, name)]
    assert any(why in v and v.startswith(src) for v in violations(g)), violations(g)


@pytest.mark.parametrize("a,b", [("gen.config", "gen.randomize"), ("gen.dataset", "gen.distributed")])
def test_the_checker_refuses_the_old_circles(a, b):
    g = graph()
    g[a] = g[a] + [(b, "")]
    g[b] = g[b] + [(a, "")]
    assert any(v.startswith("import circle") and a in v and b in v for v in violations(g))
