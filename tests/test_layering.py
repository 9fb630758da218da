"""No stage of vpnav imports a higher one (the layering rule of docs/architecture.md).

Every module under src/vpnav is parsed with `ast`; every `import vpnav.X...` and `from vpnav.X... import`
in it, at any depth (inside functions and `if TYPE_CHECKING:` blocks too), is checked against the stage order.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "src" / "vpnav"

# A module may import modules of its own rank and of lower ranks. Top-level modules (vpnav/errors.py,
# vpnav/fileio.py, ...) are helpers below every stage; vpnav/__main__.py belongs to the command line.
HELPERS = 0
STAGES = {
    "world": 1,
    "render": 2,
    "data": 3,
    "env": 4,
    "models": 5,  # models never import agents ...
    "agents": 6,  # ... agents drive models
    "eval": 7,  # eval never starts training ...
    "train": 8,  # ... training validates with eval's runner and metrics
    "experiments": 9,
    "app": 10,  # the web page: below the command line, which starts it
    "cli": 10,
    "bench": 10,
}
ENTRY_POINT = "__main__"

def module_name(path: Path, root: Path) -> str:
    parts = path.relative_to(root).with_suffix("").parts
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join((root.name, *parts))


def rank_of(module: str, root: Path) -> int | None:
    """The rank of a module `vpnav...` under `root`, None when its package has no stage."""
    parts = module.split(".")[1:]
    if not parts:
        return HELPERS  # the package itself: `import vpnav` (for its __version__)
    if parts[0] == ENTRY_POINT:
        return STAGES["cli"]
    if parts[0] in STAGES:
        return STAGES[parts[0]]
    return HELPERS if len(parts) == 1 and (root / f"{parts[0]}.py").is_file() else None


def stage_name(module: str) -> str:
    head = module.split(".")[1:2]
    return head[0] if head and head[0] in STAGES else "helpers"


def imported_modules(tree: ast.AST, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, module) of every import of the package in a parsed module, relative imports resolved."""
    package = module.split(".") if is_package else module.split(".")[:-1]
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                base = ".".join([*package[: len(package) - node.level + 1], *([base] if base else [])])
            # `from vpnav import errors` imports the module vpnav.errors
            names = [f"{base}.{a.name}" for a in node.names] if base == "vpnav" else [base]
            found += [(node.lineno, name) for name in names]
    return [(line, name) for line, name in found if name == "vpnav" or name.startswith("vpnav.")]


def layer_violations(root: Path) -> list[tuple[str, str, str]]:
    """(importing module, imported module, why) for every import of a higher stage under `root`."""
    violations = []
    for path in sorted(root.rglob("*.py")):
        module = module_name(path, root)
        rank = rank_of(module, root)
        if rank is None:
            violations.append((module, "", f"{path.relative_to(root.parent)}: its package has no stage in STAGES"))
            continue
        tree = ast.parse(path.read_text(), filename=str(path))
        for line, target in imported_modules(tree, module, path.name == "__init__.py"):
            target_rank = rank_of(target, root)
            if target_rank is None:
                violations.append((module, target, f"{module} (line {line}) imports {target}, which has no stage"))
            elif target_rank > rank:
                violations.append((module, target, f"{module} (line {line}) imports {target}: stage "
                                   f"{stage_name(module)} is below {stage_name(target)}"))
    return violations


def test_no_stage_imports_a_higher_one():
    violations = layer_violations(PACKAGE)
    assert not violations, "lower stages import higher ones:\n" + "\n".join(why for _, _, why in violations)


def test_the_walk_finds_imports_at_any_depth_and_relative_ones(tmp_path):
    root = tmp_path / "vpnav"
    files = {
        "__init__.py": "",
        "errors.py": "",
        "world/__init__.py": "from . import graph\n",
        "world/graph.py": "import vpnav.errors\nfrom vpnav import errors\nfrom ..render import topview\n",
        "render/__init__.py": "",
        "render/topview.py": "import vpnav.world.graph\n\ndef f():\n    from vpnav.data.maps import MapStore\n",
        "data/__init__.py": "",
        "data/maps.py": "from ..render import topview\n",
        "eval/__init__.py": "",
        "eval/grid.py": "from typing import TYPE_CHECKING\nif TYPE_CHECKING:\n    import vpnav.train.config\n",
        "train/config.py": "from vpnav.eval import grid\n",
        "extra/thing.py": "",
        "cli/__init__.py": "from vpnav.extra import thing\n",
    }
    for name, text in files.items():
        (root / name).parent.mkdir(parents=True, exist_ok=True)
        (root / name).write_text(text)
    assert sorted(layer_violations(root)) == [
        ("vpnav.cli", "vpnav.extra", "vpnav.cli (line 1) imports vpnav.extra, which has no stage"),
        ("vpnav.eval.grid", "vpnav.train.config",
         "vpnav.eval.grid (line 3) imports vpnav.train.config: stage eval is below train"),
        ("vpnav.extra.thing", "", "vpnav/extra/thing.py: its package has no stage in STAGES"),
        ("vpnav.render.topview", "vpnav.data.maps",
         "vpnav.render.topview (line 4) imports vpnav.data.maps: stage render is below data"),
        ("vpnav.world.graph", "vpnav.render",
         "vpnav.world.graph (line 3) imports vpnav.render: stage world is below render"),
    ]
