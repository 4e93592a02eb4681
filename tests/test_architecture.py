"""The import rules of docs/ARCHITECTURE.md, read from the code (every import statement of every module,
top-level or inside a function, and every ``importlib.import_module("polysense...")`` literal).

    core       <- everything; imports no other part of polysense
    generator  -> core
    model      -> core
    addon      -> core, model (the add-on runs the model; never the generator)
    bench, demo, cli -> anything
    nothing in core / generator / model / addon imports bench, demo or cli

Inside model: training and the top-level modules (network, gaussians, checkpoint) never import
reconstruction or evaluation; reconstruction never imports evaluation.
"""

from __future__ import annotations

import ast
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
PARTS = ("core", "generator", "model", "addon", "bench", "demo", "cli")
ALLOWED = {
    "core": {"core"},
    "generator": {"core", "generator"},
    "model": {"core", "model"},
    "addon": {"core", "model", "addon"},
    "bench": set(PARTS),
    "demo": set(PARTS),
    "cli": set(PARTS),
}
MODEL_LAYERS = {"": 0, "training": 0, "reconstruction": 1, "evaluation": 2}  # a layer imports only <= itself


def _module_name(path: Path) -> str:
    rel = path.relative_to(REPO).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(["polysense", *parts])


def _imports(path: Path) -> set[str]:
    """Absolute module names ``path`` imports (``from a import b`` counts as a.b when a.b is a module)."""
    tree = ast.parse(path.read_text(), str(path))
    here = _module_name(path)
    package = here if path.name == "__init__.py" else here.rsplit(".", 1)[0]
    out: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[: len(base) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            out.add(mod)
            out.update(f"{mod}.{a.name}" for a in node.names)
        elif (
            isinstance(node, ast.Call)
            and getattr(node.func, "attr", getattr(node.func, "id", "")) == "import_module"
            and node.args
            and isinstance(node.args[0], ast.Constant)
            and isinstance(node.args[0].value, str)
        ):
            out.add(node.args[0].value)
    return {m for m in out if m.startswith("polysense.")}


def _graph() -> dict[str, set[str]]:
    graph: dict[str, set[str]] = defaultdict(set)
    for part in PARTS:
        for path in sorted((REPO / part).rglob("*.py")):
            graph[_module_name(path)] |= _imports(path)
    return graph


def _part(module: str) -> str:
    return module.split(".")[1]


def _model_layer(module: str) -> int:
    parts = module.split(".")
    sub = parts[2] if len(parts) > 3 else ""  # polysense.model.<sub>.<module>, or a top-level model module
    return MODEL_LAYERS.get(sub, 0)


def test_every_part_is_scanned():
    graph = _graph()
    assert {_part(m) for m in graph} == set(PARTS)
    assert len(graph) > 60  # a rule that reads no module checks nothing


def test_parts_import_only_what_docs_architecture_allows():
    bad = sorted(
        f"{src} -> {dst}"
        for src, dsts in _graph().items()
        for dst in dsts
        if _part(dst) in PARTS and _part(dst) not in ALLOWED[_part(src)]
    )
    assert not bad, "imports against docs/ARCHITECTURE.md:\n" + "\n".join(bad)


def test_model_layers_point_down():
    bad = sorted(
        f"{src} -> {dst}"
        for src, dsts in _graph().items()
        if _part(src) == "model"
        for dst in dsts
        if _part(dst) == "model" and _model_layer(dst) > _model_layer(src)
    )
    assert not bad, "model layers (training < reconstruction < evaluation) imported upwards:\n" + "\n".join(bad)
