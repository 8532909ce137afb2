"""DESIGN §2's import rules, checked on the source with `ast` (nothing is imported or run).

- common/ imports nothing of services/ (nor of tests/ or bench/, which no shipped module may import);
- a service imports no other service, except that the offline tools composing several systems in one
  process (services/evaluate, the GP's training in services/gp) may import other services' core modules,
  never their nodes or __main__; services/cli.py (the dispatcher) belongs to no service;
- a core.py imports only common/ and its own service's core modules (not its node, not its __main__);
- a node imports only common/ and its own service;
- no module imports another module's private (_name) names or modules;
- the import graph of common/ and services/ has no cycle.

Every import counts, also one inside a function (a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
#: Services that may import other services' core modules (DESIGN §2).
COMPOSERS = frozenset({"evaluate", "gp"})
#: Modules of a service that are bus or process adapters, never imported by another service.
ADAPTERS = frozenset({"node", "__main__"})
PROJECT = ("common", "services", "tests", "bench")


@dataclass(frozen=True)
class Import:
    src: str  # importing module, dotted
    target: str  # imported project module, dotted (the most specific that exists)
    names: tuple[str, ...]  # names taken from it by `from target import ...` (empty for `import target`)
    line: int

    def where(self, root: Path) -> str:
        return f"{module_path(root, self.src).relative_to(root)}:{self.line}"


def module_path(root: Path, mod: str) -> Path:
    p = root.joinpath(*mod.split("."))
    return p / "__init__.py" if p.is_dir() else p.with_suffix(".py")


def modules(root: Path, tops: tuple[str, ...] = ("common", "services")) -> dict[str, Path]:
    """Dotted name -> file of every module under `tops`."""
    out: dict[str, Path] = {}
    for top in tops:
        for f in sorted((root / top).rglob("*.py")):
            parts = list(f.relative_to(root).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            out[".".join(parts)] = f
    return out


def _exists(root: Path, mod: str) -> bool:
    p = root.joinpath(*mod.split("."))
    return (p / "__init__.py").exists() or p.with_suffix(".py").exists()


def imports_of(root: Path, mod: str, path: Path) -> list[Import]:
    """The project imports of one module (third-party ones are not the project's rules)."""
    tree = ast.parse(path.read_text(), filename=str(path))
    package = mod if path.name == "__init__.py" else mod.rpartition(".")[0]
    out: list[Import] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.name.split(".")[0] in PROJECT:
                    out.append(Import(mod, a.name, (), node.lineno))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - node.level + 1]
                target = ".".join([*base, node.module] if node.module else base)
            else:
                target = node.module or ""
            if target.split(".")[0] not in PROJECT:
                continue
            names = tuple(a.name for a in node.names)
            # `from pkg import submodule` depends on the submodule itself
            subs = [n for n in names if _exists(root, f"{target}.{n}")]
            for n in subs:
                out.append(Import(mod, f"{target}.{n}", (), node.lineno))
            rest = tuple(n for n in names if n not in subs)
            if rest or not subs:
                out.append(Import(mod, target, rest, node.lineno))
    return out


def all_imports(root: Path) -> list[Import]:
    return [i for m, p in modules(root).items() for i in imports_of(root, m, p)]


def services_in(root: Path) -> frozenset[str]:
    """The service packages under services/ (services/cli.py is the dispatcher, no service)."""
    return frozenset(d.name for d in (root / "services").iterdir() if (d / "__init__.py").exists())


def service_of(mod: str, svcs: frozenset[str]) -> str | None:
    """`services.<x>[.…]` -> x; None for common/, services/cli.py and services/__init__.py."""
    parts = mod.split(".")
    return parts[1] if parts[0] == "services" and len(parts) > 1 and parts[1] in svcs else None


def leaf(mod: str) -> str:
    return mod.rsplit(".", 1)[-1]


# ---------------------------------------------------------------------- the rules, as functions of a tree


def violations(root: Path) -> dict[str, list[str]]:
    """Rule name -> the offending imports ("file:line: what"), for the tree at `root`."""
    imps = all_imports(root)
    svcs = services_in(root)
    out: dict[str, list[str]] = {"common": [], "service": [], "core": [], "node": [], "private": [], "cycle": []}
    for i in imps:
        tgt_top = i.target.split(".")[0]
        src_svc, tgt_svc = service_of(i.src, svcs), service_of(i.target, svcs)
        if i.src.split(".")[0] == "common" and tgt_top != "common":
            out["common"].append(f"{i.where(root)}: common imports {i.target}")
        elif tgt_top in ("tests", "bench"):
            out["service"].append(f"{i.where(root)}: shipped code imports {i.target}")
        if src_svc is not None and tgt_svc is not None and tgt_svc != src_svc:
            # the exception is on what is imported (never a node or __main__); a composer's node is rule "node"
            composer_ok = src_svc in COMPOSERS and leaf(i.target) not in ADAPTERS
            if not composer_ok:
                out["service"].append(f"{i.where(root)}: service {src_svc} imports {i.target} of service {tgt_svc}")
        if src_svc is not None and leaf(i.src) == "core" and tgt_top == "services":
            own_core_side = tgt_svc == src_svc and leaf(i.target) not in ADAPTERS
            other_core = src_svc in COMPOSERS and tgt_svc not in (None, src_svc) and leaf(i.target) not in ADAPTERS
            if not (own_core_side or other_core):
                out["core"].append(f"{i.where(root)}: {i.src} (a core) imports {i.target}")
        if src_svc is not None and leaf(i.src) == "node" and tgt_top == "services" and tgt_svc != src_svc:
            out["node"].append(f"{i.where(root)}: {i.src} (a node) imports {i.target}")
        private = [n for n in i.names if n.startswith("_") and not n.startswith("__")]
        private += [p for p in i.target.split(".") if p.startswith("_") and not p.startswith("__")]
        if private:
            out["private"].append(f"{i.where(root)}: {i.src} imports private {', '.join(private)} from {i.target}")
    out["cycle"] = sorted(" -> ".join(c) for c in cycles(imps))
    return out


def cycles(imps: list[Import]) -> list[list[str]]:
    """Strongly connected components of more than one module (or a self-import), via Tarjan."""
    graph: dict[str, set[str]] = {}
    for i in imps:
        if i.target != i.src or i.names:
            graph.setdefault(i.src, set()).add(i.target)
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in sorted(graph.get(v, ())):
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
            if len(comp) > 1 or v in graph.get(v, ()):
                found.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


# ---------------------------------------------------------------------- the tests


def _check(rule: str) -> None:
    bad = violations(ROOT)[rule]
    assert not bad, "\n".join(bad)


def test_the_walk_sees_the_tree() -> None:
    mods = modules(ROOT)
    assert {"common.ndt_map", "common.ndt_cells", "services.mcl.core", "services.mcl.node"} <= set(mods)
    targets = {i.target for i in imports_of(ROOT, "services.mcl.core", mods["services.mcl.core"])}
    assert {"common.ndt_map", "common.ndt_cells", "services.mcl.config"} <= targets


def test_common_imports_nothing_of_services() -> None:
    _check("common")


def test_a_service_imports_no_other_service_except_the_composers_cores() -> None:
    _check("service")


def test_a_core_imports_only_common_and_its_own_core_modules() -> None:
    _check("core")


def test_a_node_imports_only_common_and_its_own_service() -> None:
    _check("node")


def test_no_module_imports_private_names_of_another() -> None:
    _check("private")


def test_no_import_cycles() -> None:
    _check("cycle")


def test_the_rules_catch_what_they_forbid(tmp_path: Path) -> None:
    """Each rule fires on a tree that breaks it (so a passing check above is not a blind one)."""
    files = {
        "common/__init__.py": "",
        "common/a.py": "from services.x import core\n",
        "common/b.py": "import common.c\n",
        "common/c.py": "def f():\n    from common.b import g\n",
        "services/__init__.py": "",
        "services/x/__init__.py": "",
        "services/x/core.py": "from services.y.core import F\nfrom services.x.node import N\n",
        "services/x/node.py": "from services.y import node\nfrom services.x.core import _hidden\n",
        "services/y/__init__.py": "",
        "services/y/core.py": "",
        "services/y/node.py": "",
        "services/evaluate/__init__.py": "",
        "services/evaluate/core.py": "from services.y.core import F\n",
        "services/evaluate/run.py": "from services.y.node import N\n",
        "services/evaluate/__main__.py": "from services.y.core import F\n",
        "services/evaluate/node.py": "from services.y.core import F\n",
    }
    for name, text in files.items():
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_text(text)
    v = violations(tmp_path)
    assert v["common"] == ["common/a.py:1: common imports services.x.core"]
    assert any("services/x/core.py:1: service x imports services.y.core" in s for s in v["service"])
    assert any("services/evaluate/run.py:1: service evaluate imports services.y.node" in s for s in v["service"])
    for ok in ("services/evaluate/core.py", "services/evaluate/__main__.py"):  # the composer's exception
        assert not any(ok in s for s in v["service"] + v["core"])
    assert sorted(s.split(":")[1] for s in v["core"] if s.startswith("services/x/core.py")) == ["1", "2"]
    assert v["node"] == ["services/evaluate/node.py:1: services.evaluate.node (a node) imports services.y.core",
                         "services/x/node.py:1: services.x.node (a node) imports services.y.node"]
    assert v["private"] == ["services/x/node.py:2: services.x.node imports private _hidden from services.x.core"]
    assert v["cycle"] == ["common.b -> common.c", "services.x.core -> services.x.node"]
