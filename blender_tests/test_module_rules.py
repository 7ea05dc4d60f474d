"""Project-wide rules on the source of ``shlight_addon``, checked with ``ast`` (no module is imported).

* no import cycle: every import counts, top-level and inside functions, relative ones resolved, and
  ``from . import x`` counts as importing the module ``x``;
* no module-level switch of behaviour: a module-level name bound to True/False that code reads as a
  condition (``if``/``while``/``and``/``or``/``not``/conditional expression/comprehension filter) or hands
  on as a call argument or default value, or a module-level string constant that code compares with a
  literal in a condition;
* no ``except ImportError`` around an import of the package's own modules, and in the Blender glue a
  version-dependent import under ``except ImportError`` lives only in ``blender/compat.py``;
* no ``getattr`` with a literal name of the add-on's own Blender properties (``shlight``, ``shl_*``,
  ``shlight_*``): they are registered, so they exist (``hasattr`` in ``unregister`` stays allowed).

Each checker is also run on a small package written here with the faults in it, so a checker that finds
nothing cannot pass.
"""
import ast
import os
import textwrap

import pytest

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
PACKAGE = "shlight_addon"

IMPORT_ERRORS = ("ImportError", "ModuleNotFoundError")


# -- reading the package ---------------------------------------------------------------------------------
def read_modules(root, package):
    """``{dotted name: (path, ast.Module, is_package)}`` of every ``.py`` file under ``root/package``."""
    out = {}
    for folder, _dirs, files in os.walk(os.path.join(root, package)):
        for name in sorted(files):
            if not name.endswith(".py"):
                continue
            path = os.path.join(folder, name)
            parts = os.path.relpath(path, root)[:-3].split(os.sep)
            is_package = parts[-1] == "__init__"
            if is_package:
                parts = parts[:-1]
            with open(path, encoding="utf-8") as f:
                out[".".join(parts)] = (path, ast.parse(f.read(), path), is_package)
    return out


_WALKS = {}


def _nodes(tree):
    """``list(ast.walk(tree))``, made once per tree (every rule walks every module)."""
    key = id(tree)
    if key not in _WALKS:
        _WALKS[key] = (tree, list(ast.walk(tree)))
    return _WALKS[key][1]


def _resolve(module, is_package, node):
    """The absolute module an ``ImportFrom`` names (relative levels resolved)."""
    if not node.level:
        return node.module or ""
    base = module.split(".") if is_package else module.split(".")[:-1]
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def imports_of(module, is_package, tree, known):
    """Modules of ``known`` that ``module`` imports anywhere in ``tree`` (``from p import m`` -> ``p.m``
    when that is a module, else ``p``)."""
    out = set()
    for node in _nodes(tree):
        if isinstance(node, ast.Import):
            out.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node)
            for alias in node.names:
                sub = target + "." + alias.name
                out.add(sub if sub in known else target)
    return {m for m in out if m in known and m != module}


def import_graph(modules):
    return {name: imports_of(name, is_pkg, tree, modules) for name, (_p, tree, is_pkg) in modules.items()}


def cycles(graph, leave_out=frozenset()):
    """One import cycle (a list of modules, first repeated last) per strongly connected component of
    ``graph`` without the modules in ``leave_out``."""
    nodes = [n for n in sorted(graph) if n not in leave_out]
    edges = {n: sorted(m for m in graph[n] if m not in leave_out) for n in nodes}
    index, low, stack, on_stack, found = {}, {}, [], set(), []
    counter = [0]

    def strongconnect(v):       # Tarjan, recursive (the package has a few dozen modules)
        index[v] = low[v] = counter[0]
        counter[0] += 1
        stack.append(v)
        on_stack.add(v)
        for w in edges[v]:
            if w not in index:
                strongconnect(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = set()
            while True:
                w = stack.pop()
                on_stack.discard(w)
                comp.add(w)
                if w == v:
                    break
            if len(comp) > 1:
                found.append(_cycle_in(comp, edges))

    for n in nodes:
        if n not in index:
            strongconnect(n)
    return found


def _cycle_in(comp, edges):
    """A concrete cycle through the component's first module (breadth-first back to it)."""
    start = min(comp)
    paths = {start: [start]}
    frontier = [start]
    while frontier:
        nxt = []
        for v in frontier:
            for w in edges[v]:
                if w == start:
                    return paths[v] + [start]
                if w in comp and w not in paths:
                    paths[w] = paths[v] + [w]
                    nxt.append(w)
        frontier = nxt
    raise AssertionError("no cycle in a strongly connected component")


# -- module-level switches ---------------------------------------------------------------------------------
def _module_constants(tree):
    """``(bools, strings)``: module-level names bound to True/False (at module level or through ``global``
    in a function) and names bound at module level to a string literal."""
    bools, strings = set(), set()

    def targets(node):
        if isinstance(node, ast.Assign):
            return node.targets, node.value
        if isinstance(node, ast.AnnAssign) and node.value is not None:
            return [node.target], node.value
        return [], None

    def names(target):
        if isinstance(target, ast.Name):
            yield target.id
        elif isinstance(target, (ast.Tuple, ast.List)):
            for elt in target.elts:
                yield from names(elt)

    def bind(tgts, value, allowed=None):
        for t in tgts:
            pairs = zip(t.elts, value.elts) if (isinstance(t, ast.Tuple) and isinstance(value, ast.Tuple)
                                                and len(t.elts) == len(value.elts)) else [(t, value)]
            for tt, vv in pairs:
                for name in names(tt):
                    if allowed is not None and name not in allowed:
                        continue
                    if isinstance(vv, ast.Constant) and isinstance(vv.value, bool):
                        bools.add(name)
                    elif isinstance(vv, ast.Constant) and isinstance(vv.value, str) and allowed is None:
                        strings.add(name)

    def module_level(body):
        for node in body:
            tgts, value = targets(node)
            if value is not None:
                bind(tgts, value)
            for field in ("body", "orelse", "finalbody"):        # if / try blocks at module level
                if not isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                    module_level(getattr(node, field, []))
            for handler in getattr(node, "handlers", []):
                module_level(handler.body)

    module_level(tree.body)
    nodes = _nodes(tree)
    declared = {n for g in nodes if isinstance(g, ast.Global) for n in g.names}     # rebound through `global`
    if declared:
        for node in nodes:
            tgts, value = targets(node)
            if value is not None:
                bind(tgts, value, allowed=declared)
    return bools, strings


def _condition_reads(tree):
    """Expressions the code reads as a truth value (conditions, and values handed to a call or a default
    argument, where the callee branches on them), and comparisons found inside conditions."""
    truth, compares = [], []

    def condition(expr):
        truth.append(expr)
        if isinstance(expr, ast.BoolOp):
            for v in expr.values:
                condition(v)
        elif isinstance(expr, ast.UnaryOp) and isinstance(expr.op, ast.Not):
            condition(expr.operand)
        elif isinstance(expr, ast.Compare):
            compares.append(expr)
            sides = [expr.left] + list(expr.comparators)
            if any(isinstance(s, ast.Constant) and isinstance(s.value, bool) for s in sides):
                truth.extend(sides)

    for node in _nodes(tree):
        if isinstance(node, ast.Call):          # a switch handed on: f(x, FLAG) / f(mode=FLAG)
            for value in node.args + [k.value for k in node.keywords]:
                condition(value)
        elif isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):    # def f(x=FLAG)
            for value in node.args.defaults + [d for d in node.args.kw_defaults if d is not None]:
                condition(value)
        if isinstance(node, (ast.If, ast.While, ast.IfExp, ast.Assert)):
            condition(node.test)
        elif isinstance(node, ast.comprehension):
            for cond in node.ifs:
                condition(cond)
        elif isinstance(node, ast.BoolOp):
            condition(node)
    return truth, compares


def _aliases(module, is_package, tree, modules):
    """``(names, module_aliases)``: ``{local name: (module, name)}`` for ``from m import name`` and
    ``{local name: module}`` for imported modules of the package."""
    names, mods = {}, {}
    for node in _nodes(tree):
        if isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name in modules and alias.asname:
                    mods[alias.asname] = alias.name
        elif isinstance(node, ast.ImportFrom):
            target = _resolve(module, is_package, node)
            for alias in node.names:
                local = alias.asname or alias.name
                if target + "." + alias.name in modules:
                    mods[local] = target + "." + alias.name
                elif target in modules:
                    names[local] = (target, alias.name)
    return names, mods


def module_switches(modules):
    """``[(defining module, name, reading module, line)]`` for every module-level switch read as a condition."""
    consts = {m: _module_constants(tree) for m, (_p, tree, _k) in modules.items()}
    found = set()
    for reader, (_path, tree, is_pkg) in modules.items():
        names, mods = _aliases(reader, is_pkg, tree, modules)

        def owner(expr):
            if isinstance(expr, ast.Name):
                if expr.id in names:
                    return names[expr.id]
                return reader, expr.id
            if isinstance(expr, ast.Attribute) and isinstance(expr.value, ast.Name) and expr.value.id in mods:
                return mods[expr.value.id], expr.attr
            return None

        truth, compares = _condition_reads(tree)
        for expr in truth:
            hit = owner(expr)
            if hit and hit[0] in consts and hit[1] in consts[hit[0]][0]:
                found.add((hit[0], hit[1], reader, expr.lineno))
        for cmp in compares:
            sides = [cmp.left] + list(cmp.comparators)
            literal = any(isinstance(s, ast.Constant) for s in sides)
            for s in sides:
                hit = owner(s)
                if literal and hit and hit[0] in consts and hit[1] in consts[hit[0]][1]:
                    found.add((hit[0], hit[1], reader, s.lineno))
    return sorted(found)


# -- except ImportError, getattr on own properties ----------------------------------------------------------
def _catches_import_error(handler):
    t = handler.type
    caught = t.elts if isinstance(t, ast.Tuple) else [t]
    return any(isinstance(c, ast.Name) and c.id in IMPORT_ERRORS for c in caught)


def guarded_imports(modules, package):
    """``[(module, line, imported, sibling)]`` for imports inside a ``try`` that catches ImportError."""
    out = []
    for name, (_path, tree, is_pkg) in modules.items():
        for node in _nodes(tree):
            if not (isinstance(node, ast.Try) and any(_catches_import_error(h) for h in node.handlers)):
                continue
            for sub in (n for stmt in node.body for n in ast.walk(stmt)):
                if isinstance(sub, ast.Import):
                    for alias in sub.names:
                        out.append((name, sub.lineno, alias.name, alias.name.split(".")[0] == package))
                elif isinstance(sub, ast.ImportFrom):
                    target = _resolve(name, is_pkg, sub)
                    out.append((name, sub.lineno, target, target.split(".")[0] == package))
    return sorted(out)


def _own_property(name):
    return name == "shlight" or name.startswith("shl_") or name.startswith("shlight_")


def own_property_getattrs(modules):
    """``[(module, line, name)]`` for ``getattr`` with a literal name of an own property."""
    out = []
    for name, (_path, tree, _k) in modules.items():
        for node in _nodes(tree):
            if (isinstance(node, ast.Call) and isinstance(node.func, ast.Name)
                    and node.func.id == "getattr" and len(node.args) >= 2
                    and isinstance(node.args[1], ast.Constant) and isinstance(node.args[1].value, str)
                    and _own_property(node.args[1].value)):
                out.append((name, node.lineno, node.args[1].value))
    return sorted(out)


# -- the package ---------------------------------------------------------------------------------------------
MODULES = read_modules(ROOT, PACKAGE)


def _format_cycles(found):
    return "import cycles (one per group of modules that import each other):\n" + "\n".join(
        "  " + " -> ".join(c) for c in found)


def test_package_modules_are_read():
    assert {"shlight_addon", "shlight_addon.blender.compat", "shlight_addon.sh.basis"} <= set(MODULES)
    assert len(MODULES) > 40


def test_no_import_cycles():
    """The whole package's import graph (function-level imports included) has no cycle."""
    graph = import_graph(MODULES)
    found = cycles(graph, leave_out=frozenset())
    assert not found, _format_cycles(found)


def test_no_module_level_switches():
    found = module_switches(MODULES)
    assert not found, "module-level switches read as conditions:\n" + "\n".join(
        "  %s.%s read in %s:%d" % f for f in found)


def test_no_import_error_around_own_modules():
    found = [g for g in guarded_imports(MODULES, PACKAGE) if g[3]]
    assert not found, "own modules imported under except ImportError:\n" + "\n".join(
        "  %s:%d imports %s" % g[:3] for g in found)


def test_version_dependent_imports_only_in_compat():
    glue = PACKAGE + ".blender."
    found = [g for g in guarded_imports(MODULES, PACKAGE)
             if g[0].startswith(glue) and g[0] != glue + "compat"]
    assert not found, "except ImportError in the Blender glue outside compat.py:\n" + "\n".join(
        "  %s:%d imports %s" % g[:3] for g in found)


def test_no_getattr_on_own_properties():
    found = own_property_getattrs(MODULES)
    assert not found, "getattr on the add-on's own properties:\n" + "\n".join(
        "  %s:%d %r" % g for g in found)


# -- the checkers on a package with the faults in it -------------------------------------------------------
FAULTY = {
    "pkg/__init__.py": "",
    "pkg/a.py": """
        from . import b
        MODE = "fast"
        FLAG = True
        def f():
            if MODE == "fast":
                return b.g()
        """,
    "pkg/b.py": """
        from .c import h
        SLOW = False
        def g(fast=not SLOW):
            return h(SLOW, check=SLOW)
        """,
    "pkg/c.py": """
        _seen = None
        def h():
            from .a import FLAG        # a function-level import closes the cycle a -> b -> c -> a
            global _seen
            _seen = False
            return 1 if FLAG else 2
        def k(x):
            return [y for y in x if not _seen]
        """,
    "pkg/sub/__init__.py": "",
    "pkg/sub/d.py": """
        from .. import a
        try:
            from ..b import g
        except ImportError:
            g = None
        try:
            import optional_thing
        except (ModuleNotFoundError, OSError):
            optional_thing = None
        USE = False
        def m(obj):
            ok = USE or a.FLAG
            return getattr(obj, "shl_refine", None), getattr(obj, "location", None), ok, hasattr(obj, "shlight")
        """,
}


@pytest.fixture
def faulty(tmp_path):
    for rel, text in FAULTY.items():
        path = tmp_path / rel
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(textwrap.dedent(text))
    return read_modules(str(tmp_path), "pkg")


def test_checkers_find_planted_faults(faulty):
    graph = import_graph(faulty)
    assert graph["pkg.sub.d"] == {"pkg.a", "pkg.b"}          # `from .. import a` is the module pkg.a
    assert cycles(graph) == [["pkg.a", "pkg.b", "pkg.c", "pkg.a"]]
    assert cycles(graph, leave_out={"pkg.c"}) == []
    switches = {(d, n, r) for d, n, r, _line in module_switches(faulty)}
    assert switches == {("pkg.a", "MODE", "pkg.a"), ("pkg.a", "FLAG", "pkg.c"), ("pkg.c", "_seen", "pkg.c"),
                        ("pkg.sub.d", "USE", "pkg.sub.d"), ("pkg.a", "FLAG", "pkg.sub.d"),
                        ("pkg.b", "SLOW", "pkg.b")}
    assert sorted(line for d, n, r, line in module_switches(faulty) if n == "SLOW") == [4, 5]
    assert [(m, target, sibling) for m, _l, target, sibling in guarded_imports(faulty, "pkg")] == [
        ("pkg.sub.d", "pkg.b", True), ("pkg.sub.d", "optional_thing", False)]
    assert [(m, n) for m, _l, n in own_property_getattrs(faulty)] == [("pkg.sub.d", "shl_refine")]
