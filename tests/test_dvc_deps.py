"""dvc.yaml declares every code file and every parameter each stage reads — derived from the code.

Code: a stage's `cmd` runs an `ssl-lanes` subcommand; its entry is the cli module (its top-level
imports) plus the imports inside the subcommand's handler (and the cli functions it calls). From
there the import closure follows every `import` / `from … import` of each reached module — at top
level or inside functions, relative or absolute, parent packages included (Python runs their
`__init__`) — mapping module names to files through pyproject's `package-dir`. Imports under
`if TYPE_CHECKING:` never run and are left out.

Params: a taint analysis from the handler's `params` argument (the `Params` loaded from
params.yaml). Values derived from it — the `Params` object itself, a section (`params.train`,
`p = params.synth`, `dataclasses.replace(p, …)`), a project dataclass built from one — are
followed through assignments, containers, returns and calls into project functions (resolved
through imports; a method called on an unknown receiver is followed into every project method of
that name). A field access (`p.noise_sigma`) reads that field; anything the analysis does not
model — a section passed to `asdict`, a non-project call, a f-string, stored on an attribute or a
global, a `getattr` with a computed name — counts as reading the whole section (the Params object:
every section), so the analysis over-approximates what runs and never misses a read. The one
computed lookup it knows is `getattr(params, name)` where `name` derives from `params.pretext`
(`params.pretext`, `for n in params.pretext_tasks`): the pretext tasks' sections; any other
computed name reads every section. Properties of `Params` (`params.pretext_tasks`) are followed
with `self` bound to the params.

A read is covered when dvc.yaml lists its field or its whole section for the stage, or when the
stage's definition interpolates it (`${preprocess.out}/train`: DVC sees the changed path), or
when EXEMPT below says why it is left out. Declared params that are never read, whole sections of
which some field is never read, and code deps that contain no file of the closure fail too: each
stage lists exactly what it reads (README).
"""

from __future__ import annotations

import ast
import copy
import dataclasses
import functools
import re
import shlex
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
import yaml

from ssl_lanes.params import PRETEXT_TASKS, Params

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10: the backport (a test extra)
    import tomli as tomllib

REPO = Path(__file__).resolve().parents[1]

#: (stage, section, field) read on purpose without being a dependency; "*" matches any stage of a
#: foreach (preprocess@*) or any field.
EXEMPT: dict[tuple[str, str, str], str] = {
    # Worker processes: each shard is computed by one worker from its own inputs, so the shards are
    # byte-identical for any count (tests/test_dvc_pipeline.py changes it and expects no re-run).
    ("preprocess@*", "preprocess", "workers"): "parallelism only",
}


# ------------------------------------------------------------------------------------------
# The project: modules, files and the import closure
# ------------------------------------------------------------------------------------------


@dataclass
class Module:
    name: str
    path: Path  # absolute
    tree: ast.Module
    is_package: bool

    @property
    def package(self) -> str:
        return self.name if self.is_package else self.name.rpartition(".")[0]


def _package_dirs(root: Path) -> dict[str, str]:
    pyproject = tomllib.loads((root / "pyproject.toml").read_text())
    return dict(pyproject["tool"]["setuptools"]["package-dir"])


@functools.cache
def load_modules(root: Path) -> dict[str, Module]:
    """Every module under pyproject's package-dir mapping, by dotted name (do not mutate)."""
    modules: dict[str, Module] = {}
    # Shorter prefixes first, so a subpackage's own mapping (ssl_lanes.train → train/) wins.
    for prefix, folder in sorted(_package_dirs(root).items(), key=lambda kv: len(kv[0])):
        base = root / folder
        for path in sorted(base.rglob("*.py")):
            if "__pycache__" in path.parts:
                continue
            rel = path.relative_to(base).with_suffix("")
            parts = [prefix, *rel.parts]
            is_package = parts[-1] == "__init__"
            if is_package:
                parts.pop()
            name = ".".join(parts)
            modules[name] = Module(name, path, ast.parse(path.read_text(), str(path)),
                                   is_package)
    return modules


def _is_type_checking(node: ast.If) -> bool:
    t = node.test
    return (isinstance(t, ast.Name) and t.id == "TYPE_CHECKING") or (
        isinstance(t, ast.Attribute) and t.attr == "TYPE_CHECKING")


def _walk_runtime(nodes: Iterable[ast.AST]) -> Iterator[ast.AST]:
    """ast.walk over `nodes`, skipping `if TYPE_CHECKING:` bodies."""
    stack = list(nodes)[::-1]
    while stack:
        node = stack.pop()
        yield node
        children = list(ast.iter_child_nodes(node))
        if isinstance(node, ast.If) and _is_type_checking(node):
            children = node.orelse
        stack.extend(reversed(children))


def _parents(name: str) -> list[str]:
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def imported_modules(module: Module, nodes: Iterable[ast.AST], modules: dict[str, Module]
                     ) -> set[str]:
    """Project modules the import statements among `nodes` (walked deeply) load."""
    found: set[str] = set()
    for node in _walk_runtime(nodes):
        targets: list[str] = []
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = _absolute(module, node)
            targets = [base] + [f"{base}.{a.name}" for a in node.names if a.name != "*"]
        for t in targets:
            found.update(p for p in _parents(t) if p in modules)
    return found


def _absolute(module: Module, node: ast.ImportFrom) -> str:
    if not node.level:
        return node.module or ""
    base = module.package.split(".")
    base = base[:len(base) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def closure(start: set[str], modules: dict[str, Module]) -> set[str]:
    """Modules reachable from `start` through every import of every reached module."""
    seen: set[str] = set()
    todo = [p for s in start for p in _parents(s) if p in modules]
    while todo:
        name = todo.pop()
        if name in seen:
            continue
        seen.add(name)
        todo.extend(imported_modules(modules[name], modules[name].tree.body, modules) - seen)
    return seen


def _functions(tree: ast.Module) -> dict[str, ast.FunctionDef]:
    return {n.name: n for n in tree.body if isinstance(n, ast.FunctionDef)}


def subcommand_handlers(cli: Module) -> dict[str, str]:
    """`sub.add_parser("name")` … `var.set_defaults(func=handler)` in the cli module."""
    parsers: dict[str, str] = {}
    handlers: dict[str, str] = {}
    for node in ast.walk(cli.tree):
        if (isinstance(node, ast.Assign) and isinstance(node.value, ast.Call)
                and isinstance(node.value.func, ast.Attribute)
                and node.value.func.attr == "add_parser"
                and isinstance(node.targets[0], ast.Name)):
            parsers[node.targets[0].id] = ast.literal_eval(node.value.args[0])
        if (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute)
                and node.func.attr == "set_defaults"
                and isinstance(node.func.value, ast.Name)):
            for kw in node.keywords:
                if kw.arg == "func" and isinstance(kw.value, ast.Name):
                    handlers[node.func.value.id] = kw.value.id
    return {parsers[var]: fn for var, fn in handlers.items()}


def cli_entry(root: Path) -> str:
    pyproject = tomllib.loads((root / "pyproject.toml").read_text())
    return pyproject["project"]["scripts"]["ssl-lanes"].split(":")[0]


def handler_functions(cli: Module, handler: str) -> list[ast.FunctionDef]:
    """The handler and the cli functions it calls by name, transitively."""
    fns = _functions(cli.tree)
    out, todo = [], [handler]
    while todo:
        name = todo.pop()
        if name not in fns or fns[name] in out:
            continue
        out.append(fns[name])
        todo += [n.func.id for n in ast.walk(fns[name])
                 if isinstance(n, ast.Call) and isinstance(n.func, ast.Name)]
    return out


def stage_modules(subcommand: str, modules: dict[str, Module], root: Path) -> set[str]:
    cli = modules[cli_entry(root)]
    handler = subcommand_handlers(cli)[subcommand]
    top = [n for n in cli.tree.body if not isinstance(n, (ast.FunctionDef, ast.ClassDef))]
    start = {cli.name} | imported_modules(cli, top, modules)
    start |= imported_modules(cli, handler_functions(cli, handler), modules)
    out = {cli.name}
    for name in start:
        out |= closure({name}, modules) if name != cli.name else _parents_in(name, modules)
    return out


def _parents_in(name: str, modules: dict[str, Module]) -> set[str]:
    return {p for p in _parents(name) if p in modules}


# ------------------------------------------------------------------------------------------
# Params read: taint analysis from the handler's `params` argument
# ------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Root:
    """The Params object loaded from params.yaml."""


@dataclass(frozen=True)
class Sec:
    name: str


@dataclass(frozen=True)
class Obj:
    """An instance of a project dataclass built with tainted field values."""

    cls: str
    fields: tuple[tuple[str, frozenset], ...]

    def get(self, name: str) -> frozenset:
        return next((v for k, v in self.fields if k == name), frozenset())


@dataclass(frozen=True)
class TaskName:
    """A value derived from `params.pretext`: the name(s) of the configured pretext task(s)."""


Vals = frozenset
EMPTY: frozenset = frozenset()


@dataclass
class Func:
    module: Module
    node: ast.FunctionDef | ast.AsyncFunctionDef
    kind: str = "function"  # function | method | classmethod | staticmethod
    outer: dict[str, frozenset] | None = None  # enclosing function's environment (nested defs)
    outer_symbols: dict[str, Any] | None = None


@dataclass
class Cls:
    module: Module
    node: ast.ClassDef
    is_dataclass: bool
    fields: list[str]
    methods: dict[str, Func]


def _decorator_names(node: ast.AST) -> set[str]:
    names = set()
    for d in getattr(node, "decorator_list", []):
        d = d.func if isinstance(d, ast.Call) else d
        names.add(d.attr if isinstance(d, ast.Attribute) else getattr(d, "id", ""))
    return names


def _make_class(module: Module, node: ast.ClassDef) -> Cls:
    methods, fields = {}, []
    for item in node.body:
        if isinstance(item, (ast.FunctionDef, ast.AsyncFunctionDef)):
            dec = _decorator_names(item)
            kind = ("classmethod" if "classmethod" in dec else
                    "staticmethod" if "staticmethod" in dec else "method")
            methods[item.name] = Func(module, item, kind)
        elif isinstance(item, ast.AnnAssign) and isinstance(item.target, ast.Name):
            if "ClassVar" not in ast.unparse(item.annotation):
                fields.append(item.target.id)
    return Cls(module, node, "dataclass" in _decorator_names(node), fields, methods)


class Analysis:
    """Which (section, field | None) the code reachable from one handler reads."""

    def __init__(self, modules: dict[str, Module], reachable: set[str]) -> None:
        self.modules = {k: v for k, v in modules.items() if k in reachable}
        defaults = Params()
        #: section name → whether it is a dataclass (else a scalar such as `pretext`)
        self.sections = {f.name: dataclasses.is_dataclass(getattr(defaults, f.name))
                         for f in dataclasses.fields(Params)}
        self.fields = {s: [f.name for f in dataclasses.fields(getattr(defaults, s))]
                       for s, is_dc in self.sections.items() if is_dc}
        self.reads: set[tuple[str, str | None]] = set()
        self.why: dict[tuple[str, str | None], str] = {}
        self._symbols = {name: self._module_symbols(m) for name, m in self.modules.items()}
        self.classes = [c for syms in self._symbols.values() for c in syms.values()
                        if isinstance(c, Cls)]
        self.class_by_name = {f"{c.module.name}.{c.node.name}": c for c in self.classes}
        self._memo: dict[tuple, frozenset] = {}

    # --- symbols ---------------------------------------------------------------------------

    def _module_symbols(self, module: Module) -> dict[str, Any]:
        syms: dict[str, Any] = {}

        def visit(body: list[ast.stmt]) -> None:
            for node in body:
                if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef)):
                    syms[node.name] = Func(module, node)
                elif isinstance(node, ast.ClassDef):
                    syms[node.name] = _make_class(module, node)
                elif isinstance(node, (ast.Import, ast.ImportFrom)):
                    syms.update(self._import_symbols(module, node))
                elif isinstance(node, ast.If) and not _is_type_checking(node):
                    visit(node.body)
                    visit(node.orelse)
                elif isinstance(node, ast.Try):
                    visit(node.body)
                    for h in node.handlers:
                        visit(h.body)

        visit(module.tree.body)
        return syms

    def _import_symbols(self, module: Module, node: ast.Import | ast.ImportFrom) -> dict:
        out: dict[str, Any] = {}
        if isinstance(node, ast.Import):
            for a in node.names:
                target = a.name if a.asname else a.name.split(".")[0]
                out[a.asname or target] = ("module", target)
        else:
            base = _absolute(module, node)
            for a in node.names:
                out[a.asname or a.name] = ("from", base, a.name)
        return out

    def resolve_symbol(self, syms: dict[str, Any], name: str, depth: int = 0) -> Any:
        s = syms.get(name)
        if isinstance(s, tuple) and depth < 20:
            if s[0] == "module":
                return ("module", s[1])
            base, attr = s[1], s[2]
            if f"{base}.{attr}" in self.modules:
                return ("module", f"{base}.{attr}")
            if base in self._symbols:
                return self.resolve_symbol(self._symbols[base], attr, depth + 1)
            return None
        return s

    # --- reads and escapes -----------------------------------------------------------------

    def read(self, section: str, fld: str | None, node: ast.AST, module: Module) -> None:
        key = (section, fld)
        self.reads.add(key)
        self.why.setdefault(key, f"{module.path.name}:{getattr(node, 'lineno', '?')}")

    def escape(self, vals: frozenset, node: ast.AST, module: Module) -> None:
        for v in vals:
            if isinstance(v, Root):
                for s in self.sections:
                    self.read(s, None, node, module)
            elif isinstance(v, Sec):
                self.read(v.name, None, node, module)
            elif isinstance(v, Obj):
                for _, fv in v.fields:
                    self.escape(fv, node, module)

    # --- functions -------------------------------------------------------------------------

    def run(self, func: Func, bindings: dict[str, frozenset]) -> frozenset:
        outer = tuple(sorted((k, v) for k, v in (func.outer or {}).items() if v))
        key = (id(func.node), tuple(sorted((k, v) for k, v in bindings.items() if v)), outer)
        if key in self._memo:
            return self._memo[key]
        self._memo[key] = EMPTY
        env: dict[str, frozenset] = dict(func.outer or {})
        env.update(bindings)
        symbols = dict(self._symbols[func.module.name])
        symbols.update(func.outer_symbols or {})
        walker = _Walker(self, func, env, symbols)
        for _ in range(2):  # a second pass sees values assigned later in loops
            walker.block(func.node.body)
        self._memo[key] = walker.returns
        return walker.returns

    def bind(self, func: Func, offset: int, args: list[tuple[ast.expr, frozenset]],
             kwargs: list[tuple[str | None, frozenset]], node: ast.AST, module: Module
             ) -> dict[str, frozenset]:
        a = func.node.args
        positional = [p.arg for p in a.posonlyargs + a.args][offset:]
        names = {p.arg for p in a.posonlyargs + a.args + a.kwonlyargs}
        out: dict[str, frozenset] = {}
        for i, (expr, vals) in enumerate(args):
            if isinstance(expr, ast.Starred) or i >= len(positional):
                self.escape(vals, node, module)  # into *args: not followed
            else:
                out[positional[i]] = vals
        for name, vals in kwargs:
            if name in names:
                out[name] = vals
            else:
                self.escape(vals, node, module)
        return out

    def call(self, target: Any, via: str, args: list, kwargs: list, node: ast.AST,
             module: Module, receiver: frozenset = EMPTY) -> frozenset | None:
        """Follow a call into a project function/class; None when `target` is not one."""
        if isinstance(target, Func):
            offset = 0
            if target.kind in ("method", "classmethod") and via == "instance":
                offset = 1
            elif target.kind == "classmethod" and via == "class":
                offset = 1
            bindings = self.bind(target, offset, args, kwargs, node, module)
            if target.kind == "method" and via == "instance" and receiver:
                bindings[target.node.args.args[0].arg] = receiver  # self
            return self.run(target, bindings)
        if isinstance(target, Cls):
            init = target.methods.get("__init__")
            if init is not None:
                self.run(init, self.bind(init, 1, args, kwargs, node, module))
                return EMPTY
            if target.is_dataclass:
                values: dict[str, frozenset] = {}
                for i, (expr, vals) in enumerate(args):
                    if isinstance(expr, ast.Starred) or i >= len(target.fields):
                        self.escape(vals, node, module)
                    else:
                        values[target.fields[i]] = vals
                for name, vals in kwargs:
                    if name in target.fields:
                        values[name] = vals
                    else:
                        self.escape(vals, node, module)
                if any(values.values()):
                    every = {f: values.get(f, EMPTY) for f in target.fields}
                    return frozenset({Obj(f"{target.module.name}.{target.node.name}",
                                          tuple(sorted(every.items())))})
                return EMPTY
            for vals in [v for _, v in args] + [v for _, v in kwargs]:
                self.escape(vals, node, module)  # a class we do not model
            return EMPTY
        return None


class _Walker:
    """Abstract interpretation of one function body: the values derived from params."""

    def __init__(self, an: Analysis, func: Func, env: dict[str, frozenset],
                 symbols: dict[str, Any]) -> None:
        self.an, self.func, self.env, self.symbols = an, func, env, symbols
        self.module = func.module
        self.returns: frozenset = EMPTY
        self.globals: set[str] = set()
        self.local_defs: dict[str, Func] = {}

    # --- statements ------------------------------------------------------------------------

    def block(self, body: list[ast.stmt]) -> None:
        for stmt in body:
            self.stmt(stmt)

    def stmt(self, s: ast.stmt) -> None:  # noqa: C901 - one case per statement kind
        if isinstance(s, (ast.FunctionDef, ast.AsyncFunctionDef)):
            for d in s.decorator_list + s.args.defaults + [d for d in s.args.kw_defaults if d]:
                self.expr(d)
            nested = Func(self.module, s, "function", self.env, self.symbols)
            self.local_defs[s.name] = nested
            self.an.run(nested, {})  # it may run later, reading what it captured
        elif isinstance(s, ast.ClassDef):
            cls = _make_class(self.module, s)
            self.symbols[s.name] = cls
            for m in cls.methods.values():
                m.outer, m.outer_symbols = self.env, self.symbols
                self.an.run(m, {})
        elif isinstance(s, (ast.Import, ast.ImportFrom)):
            self.symbols.update(self.an._import_symbols(self.module, s))
        elif isinstance(s, ast.Assign):
            v = self.expr(s.value)
            for t in s.targets:
                self.assign(t, v)
        elif isinstance(s, ast.AnnAssign):
            if s.value is not None:
                self.assign(s.target, self.expr(s.value))
        elif isinstance(s, ast.AugAssign):
            v = self.expr(s.value) | self.expr(s.target)
            self.an.escape(v, s, self.module)
        elif isinstance(s, ast.Return):
            if s.value is not None:
                self.returns = self.returns | self.expr(s.value)
        elif isinstance(s, (ast.For, ast.AsyncFor)):
            self.assign(s.target, self.expr(s.iter))
            self.block(s.body)
            self.block(s.orelse)
        elif isinstance(s, ast.While):
            self.expr(s.test)
            self.block(s.body)
            self.block(s.orelse)
        elif isinstance(s, ast.If):
            self.expr(s.test)
            if not _is_type_checking(s):
                self.block(s.body)
            self.block(s.orelse)
        elif isinstance(s, (ast.With, ast.AsyncWith)):
            for item in s.items:
                v = self.expr(item.context_expr)
                if item.optional_vars is not None:
                    self.assign(item.optional_vars, v)
            self.block(s.body)
        elif isinstance(s, (ast.Try, ast.TryStar)):
            self.block(s.body)
            for h in s.handlers:
                if h.type is not None:
                    self.expr(h.type)
                self.block(h.body)
            self.block(s.orelse)
            self.block(s.finalbody)
        elif isinstance(s, ast.Expr):
            self.expr(s.value)
        elif isinstance(s, (ast.Global, ast.Nonlocal)):
            self.globals.update(s.names)
        elif isinstance(s, ast.Raise):
            for e in (s.exc, s.cause):
                if e is not None:
                    self.an.escape(self.expr(e), s, self.module)
        elif isinstance(s, ast.Assert):
            self.expr(s.test)
            if s.msg is not None:
                self.an.escape(self.expr(s.msg), s, self.module)
        elif isinstance(s, ast.Delete):
            for t in s.targets:
                self.expr(t)
        elif isinstance(s, (ast.Pass, ast.Break, ast.Continue)):
            pass
        else:  # match statements and anything newer: not modelled, so everything escapes
            for node in ast.walk(s):
                if isinstance(node, ast.expr):
                    self.an.escape(self.expr(node), s, self.module)

    def assign(self, target: ast.expr, v: frozenset) -> None:
        if isinstance(target, ast.Name):
            if target.id in self.globals:
                self.an.escape(v, target, self.module)  # module state: not followed
            self.env[target.id] = self.env.get(target.id, EMPTY) | v
        elif isinstance(target, (ast.Tuple, ast.List)):
            for t in target.elts:
                self.assign(t.value if isinstance(t, ast.Starred) else t, v)
        else:  # attribute or item of some object: not followed
            self.expr(target)
            self.an.escape(v, target, self.module)

    # --- expressions -----------------------------------------------------------------------

    def expr(self, e: ast.expr | None) -> frozenset:  # noqa: C901 - one case per node kind
        an, mod = self.an, self.module
        if e is None or isinstance(e, ast.Constant):
            return EMPTY
        if isinstance(e, ast.Name):
            return self.env.get(e.id, EMPTY)
        if isinstance(e, ast.Attribute):
            return self.attribute(self.expr(e.value), e.attr, e)
        if isinstance(e, ast.Call):
            return self.call(e)
        if isinstance(e, ast.BoolOp):
            return frozenset().union(*(self.expr(v) for v in e.values))
        if isinstance(e, ast.IfExp):
            self.expr(e.test)
            return self.expr(e.body) | self.expr(e.orelse)
        if isinstance(e, ast.NamedExpr):
            v = self.expr(e.value)
            self.assign(e.target, v)
            return v
        if isinstance(e, ast.Compare):
            vals = [self.expr(x) for x in [e.left, *e.comparators]]
            if not all(isinstance(op, (ast.Is, ast.IsNot)) for op in e.ops):
                for v in vals:
                    an.escape(v, e, mod)
            return EMPTY
        if isinstance(e, (ast.Tuple, ast.List, ast.Set)):
            return frozenset().union(*(self.expr(x) for x in e.elts))
        if isinstance(e, ast.Dict):
            for k in e.keys:
                an.escape(self.expr(k), e, mod)
            return frozenset().union(*(self.expr(v) for v in e.values))
        if isinstance(e, ast.Starred):
            return self.expr(e.value)
        if isinstance(e, ast.Subscript):
            an.escape(self.expr(e.slice), e, mod)
            return self.expr(e.value)
        if isinstance(e, ast.Slice):
            for x in (e.lower, e.upper, e.step):
                an.escape(self.expr(x), e, mod)
            return EMPTY
        if isinstance(e, (ast.ListComp, ast.SetComp, ast.GeneratorExp, ast.DictComp)):
            saved = dict(self.env)
            for g in e.generators:
                self.assign(g.target, self.expr(g.iter))
                for cond in g.ifs:
                    self.expr(cond)
            if isinstance(e, ast.DictComp):
                an.escape(self.expr(e.key), e, mod)
                out = self.expr(e.value)
            else:
                out = self.expr(e.elt)
            self.env = {**saved, **{k: v for k, v in self.env.items() if k in saved}}
            return out
        if isinstance(e, ast.Lambda):
            saved = dict(self.env)
            an.escape(self.expr(e.body), e, mod)  # the lambda's result goes who knows where
            self.env = saved
            return EMPTY
        if isinstance(e, (ast.Await, ast.Yield, ast.YieldFrom)):
            v = self.expr(e.value)
            if not isinstance(e, ast.Await):
                self.returns = self.returns | v
            return v
        # BinOp, UnaryOp, JoinedStr, FormattedValue, …: a params value used as data
        for child in ast.iter_child_nodes(e):
            if isinstance(child, ast.expr):
                an.escape(self.expr(child), e, mod)
        return EMPTY

    def attribute(self, base: frozenset, attr: str, node: ast.AST) -> frozenset:
        an, mod = self.an, self.module
        out: set = set()
        for v in base:
            if isinstance(v, Root):
                params_cls = an.class_by_name.get("ssl_lanes.params.Params")
                prop = params_cls.methods.get(attr) if params_cls is not None else None
                if an.sections.get(attr):
                    out.add(Sec(attr))
                elif attr in an.sections:
                    an.read(attr, None, node, mod)  # a scalar section (`pretext`)
                    if attr == "pretext":
                        out.add(TaskName())
                elif prop is not None and {"property", "cached_property"} & _decorator_names(
                        prop.node):  # e.g. `params.pretext_tasks`: follow it, self = Params
                    out |= an.run(prop, {prop.node.args.args[0].arg: frozenset({v})})
                else:
                    an.escape(frozenset({v}), node, mod)
            elif isinstance(v, Sec):
                if attr in an.fields[v.name]:
                    an.read(v.name, attr, node, mod)
                else:
                    an.escape(frozenset({v}), node, mod)
            elif isinstance(v, Obj):
                cls = an.class_by_name.get(v.cls)
                method = cls.methods.get(attr) if cls is not None else None
                if attr in dict(v.fields):
                    out |= v.get(attr)
                elif method is not None and method.kind == "method":
                    # A property's value, or a bound method (called here or later): follow it
                    # with `self` bound to the object.
                    got = an.run(method, {method.node.args.args[0].arg: frozenset({v})})
                    if {"property", "cached_property"} & _decorator_names(method.node):
                        out |= got
                else:
                    an.escape(frozenset({v}), node, mod)
        return frozenset(out)

    def _targets(self, func: ast.expr) -> tuple[list[Any], str]:
        """Project functions/classes `func` may name, and how they are called."""
        if isinstance(func, ast.Name):
            if func.id in self.local_defs:
                return [self.local_defs[func.id]], "plain"
            t = self.an.resolve_symbol(self.symbols, func.id)
            return ([t], "plain") if isinstance(t, (Func, Cls)) else ([], "plain")
        if isinstance(func, ast.Attribute):
            owner = None
            if isinstance(func.value, ast.Name) and func.value.id not in self.env:
                owner = self.an.resolve_symbol(self.symbols, func.value.id)
            elif isinstance(func.value, ast.Attribute):
                owner = self._module_attr(func.value)
            if isinstance(owner, tuple) and owner[0] == "module":
                name = f"{owner[1]}.{func.attr}"
                if name in self.an.modules:
                    return [], "plain"
                syms = self.an._symbols.get(owner[1])
                t = self.an.resolve_symbol(syms, func.attr) if syms else None
                return ([t], "plain") if isinstance(t, (Func, Cls)) else ([], "plain")
            if isinstance(owner, Cls):
                m = owner.methods.get(func.attr)
                return ([m], "class") if m else ([], "class")
            cands = [c.methods[func.attr] for c in self.an.classes if func.attr in c.methods]
            return cands, "instance"
        return [], "plain"

    def _module_attr(self, e: ast.Attribute) -> Any:
        if isinstance(e.value, ast.Name):
            owner = self.an.resolve_symbol(self.symbols, e.value.id)
        elif isinstance(e.value, ast.Attribute):
            owner = self._module_attr(e.value)
        else:
            return None
        if isinstance(owner, tuple) and owner[0] == "module":
            name = f"{owner[1]}.{e.attr}"
            if name in self.an.modules:
                return ("module", name)
            syms = self.an._symbols.get(owner[1])
            return self.an.resolve_symbol(syms, e.attr) if syms else None
        return None

    def _callee_name(self, func: ast.expr) -> str:
        return func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", "")

    def call(self, e: ast.Call) -> frozenset:
        an, mod = self.an, self.module
        func_vals = self.expr(e.func)  # reads along the callee's own chain (`p.x.method()`)
        args = [(a, self.expr(a)) for a in e.args]
        kwargs = [(k.arg, self.expr(k.value)) for k in e.keywords]
        name = self._callee_name(e.func)
        targets, via = self._targets(e.func)
        tainted = any(v for _, v in args) or any(v for _, v in kwargs)
        if name == "replace" and not targets and args:  # dataclasses.replace: same section
            return args[0][1]
        if name == "getattr" and not targets and len(e.args) >= 2:
            return self.getattr(e, args)
        if name in ("isinstance", "len", "id", "type") and not targets:
            return EMPTY
        if name == "load_params" and targets:
            return frozenset({Root()})
        if not targets:
            if func_vals:
                an.escape(func_vals, e, mod)  # calling something params handed us
            if tainted:
                for v in [v for _, v in args] + [v for _, v in kwargs]:
                    an.escape(v, e, mod)
            return EMPTY
        receiver = self.expr(e.func.value) if isinstance(e.func, ast.Attribute) else EMPTY
        out = EMPTY
        for t in targets:
            got = an.call(t, via, args, kwargs, e, mod, receiver)
            out = out | (got or EMPTY)
        return out

    def getattr(self, e: ast.Call, args: list) -> frozenset:
        base = args[0][1]
        name = e.args[1]
        if isinstance(name, ast.Constant) and isinstance(name.value, str):
            return self.attribute(base, name.value, e)
        if any(isinstance(v, Root) for v in base) and TaskName() in args[1][1]:
            # getattr(params, <a pretext task name>): the sections of the pretext tasks.
            out = frozenset(Sec(t) for t in PRETEXT_TASKS if t != "none")
            self.an.escape(base - frozenset({Root()}), e, self.module)
            return out
        self.an.escape(base, e, self.module)
        return EMPTY


def params_read(subcommand: str, modules: dict[str, Module], root: Path
                ) -> tuple[set[tuple[str, str | None]], dict]:
    reachable = stage_modules(subcommand, modules, root)
    an = Analysis(modules, reachable)
    cli = modules[cli_entry(root)]
    handler = _functions(cli.tree)[subcommand_handlers(cli)[subcommand]]
    argnames = [a.arg for a in handler.args.args]
    an.run(Func(cli, handler), {argnames[1]: frozenset({Root()})})
    return an.reads, an.why


# ------------------------------------------------------------------------------------------
# dvc.yaml: stages, resolved deps and declared params
# ------------------------------------------------------------------------------------------

_VAR = re.compile(r"\$\{\s*([^}\s]+)\s*\}")


def _lookup(params: dict, dotted: str) -> Any:
    node: Any = params
    for part in dotted.split("."):
        node = node[part]
    return node


def _interpolate(value: Any, ctx: dict) -> Any:
    if isinstance(value, str):
        whole = _VAR.fullmatch(value)
        if whole:
            return _lookup(ctx, whole.group(1))
        return _VAR.sub(lambda m: str(_lookup(ctx, m.group(1))), value)
    if isinstance(value, list):
        return [_interpolate(v, ctx) for v in value]
    if isinstance(value, dict):
        return {_interpolate(k, ctx): _interpolate(v, ctx) for k, v in value.items()}
    return value


@dataclass
class Stage:
    name: str
    raw: dict  # before interpolation
    resolved: dict

    @property
    def interpolated(self) -> set[str]:
        """Params whose values appear in the stage's definition (paths, cmd)."""
        return set(_VAR.findall(yaml.safe_dump(self.raw))) - {"item", "key"}

    @property
    def deps(self) -> list[str]:
        return [str(d) for d in self.resolved.get("deps", [])]

    def declared_params(self) -> set[tuple[str, str | None]]:
        out: set[tuple[str, str | None]] = set()
        for p in self.resolved.get("params", []):
            if isinstance(p, dict):
                raise AssertionError(f"{self.name}: params of another file are not supported: {p}")
            section, _, fld = str(p).partition(".")
            out.add((section, fld or None))
        return out


def load_stages(dvc_yaml: dict, params: dict) -> list[Stage]:
    assert "vars" not in dvc_yaml, "dvc.yaml vars: are not supported by this test"
    stages = []
    for name, body in dvc_yaml["stages"].items():
        if "foreach" in body:
            items = body["foreach"]
            pairs = (items.items() if isinstance(items, dict) else
                     ((str(i), i) for i in items))
            for key, item in pairs:
                ctx = {**params, "item": item, "key": key}
                stages.append(Stage(f"{name}@{key}", copy.deepcopy(body["do"]),
                                    _interpolate(body["do"], ctx)))
        else:
            stages.append(Stage(name, body, _interpolate(body, params)))
    return stages


def subcommand_of(stage: Stage) -> str:
    words = shlex.split(stage.resolved["cmd"])
    assert words[0] == "ssl-lanes", f"{stage.name}: cmd must run ssl-lanes: {words}"
    rest = words[1:]
    assert not any(w.startswith("--params") for w in rest[:1]), \
        f"{stage.name}: a --params file other than params.yaml is not supported"
    return rest[0]


# ------------------------------------------------------------------------------------------
# The check
# ------------------------------------------------------------------------------------------


def _exemption(stage: str, section: str, fld: str | None) -> tuple[str, str, str] | None:
    for key in EXEMPT:
        st, sec, f = key
        stage_ok = st == stage or (st.endswith("@*") and stage.startswith(st[:-1]))
        if stage_ok and sec == section and (f == "*" or f == fld):
            return key
    return None


def _code_roots(root: Path) -> list[str]:
    return sorted(set(_package_dirs(root).values()))


@functools.cache
def analyse(root: Path, subcommand: str) -> tuple[set[str], set, dict]:
    """Files the subcommand imports, the params it reads, and where each read is."""
    modules = load_modules(root)
    files = {str(modules[m].path.relative_to(root))
             for m in stage_modules(subcommand, modules, root)}
    return (files, *params_read(subcommand, modules, root))


def _code_problems(stage: Stage, files: set[str], project_files: set[str],
                   code_roots: list[str]) -> list[str]:
    deps = [d.rstrip("/") for d in stage.deps]
    problems = [f"{stage.name}: code dep missing: {f}" for f in sorted(files)
                if not any(f == d or f.startswith(d + "/") for d in deps)]
    for d in deps:
        in_code = any(d == r or d.startswith(r + "/") or r.startswith(d + "/")
                      for r in code_roots)
        under = sorted(f for f in project_files if f == d or f.startswith(d + "/"))
        unused = [f for f in under if f not in files]
        if in_code and unused:
            what = ("never imported" if len(unused) == len(under) else
                    "covers files never imported: " + ", ".join(unused))
            problems.append(f"{stage.name}: code dep {d} {what}")
    return problems


def _param_problems(stage: Stage, reads: set, why: dict, params: dict,
                    used_exemptions: set) -> list[str]:
    declared = stage.declared_params()
    tracked = {tuple(p.split(".", 1)) for p in stage.interpolated if "." in p}

    def exempt(sec: str, fld: str | None) -> bool:
        key = _exemption(stage.name, sec, fld)
        if key is not None:
            used_exemptions.add(key)
        return key is not None

    read_fields: set[tuple[str, str | None]] = set()  # a whole-section read reads each field
    for sec, fld in reads:
        if fld is None and isinstance(params.get(sec), dict):
            read_fields |= {(sec, f) for f in params[sec]}
        else:
            read_fields.add((sec, fld))
    problems = []
    for sec, fld in sorted(read_fields, key=str):
        where = why.get((sec, fld)) or why.get((sec, None), "")
        ok = (sec, None) in declared or exempt(sec, fld) or (
            fld is not None and ((sec, fld) in declared or (sec, fld) in tracked))
        if not ok:
            name = sec if fld is None else f"{sec}.{fld}"
            problems.append(f"{stage.name}: param not declared: {name} (read at {where})")
    for sec, fld in sorted(declared, key=str):
        if fld is not None and (sec, fld) not in read_fields:
            problems.append(f"{stage.name}: param declared but never read: {sec}.{fld}")
        if fld is None:
            values = params.get(sec)
            unread = ([f for f in values if (sec, f) not in read_fields]
                      if isinstance(values, dict) else
                      [] if (sec, None) in read_fields else [sec])
            if unread:
                problems.append(f"{stage.name}: whole section {sec} declared but "
                                f"{', '.join(unread)} never read")
    return problems


def check(root: Path, dvc_yaml: dict | None = None, params: dict | None = None) -> list[str]:
    """Everything dvc.yaml misses or over-declares, one line each (empty: it is truthful)."""
    if dvc_yaml is None:
        dvc_yaml = yaml.safe_load((root / "dvc.yaml").read_text())
    if params is None:
        params = yaml.safe_load((root / "params.yaml").read_text())
    code_roots = _code_roots(root)
    project_files = {str(m.path.relative_to(root)) for m in load_modules(root).values()}
    problems: list[str] = []
    used: set[tuple[str, str, str]] = set()
    for stage in load_stages(dvc_yaml, params):
        files, reads, why = analyse(root, subcommand_of(stage))
        problems += _code_problems(stage, files, project_files, code_roots)
        problems += _param_problems(stage, reads, why, params, used)
    for key in sorted(set(EXEMPT) - used):
        problems.append(f"exemption {key} matches no read any more: remove it")
    return problems


# ------------------------------------------------------------------------------------------
# Tests
# ------------------------------------------------------------------------------------------


def test_dvc_yaml_declares_everything_each_stage_reads() -> None:
    problems = check(REPO)
    assert not problems, "dvc.yaml is not truthful:\n" + "\n".join(problems)


@pytest.fixture(scope="module")
def repo_yaml() -> tuple[dict, dict]:
    return (yaml.safe_load((REPO / "dvc.yaml").read_text()),
            yaml.safe_load((REPO / "params.yaml").read_text()))


def test_a_dropped_code_dep_is_reported(repo_yaml: tuple[dict, dict]) -> None:
    dvc_yaml, params = copy.deepcopy(repo_yaml[0]), repo_yaml[1]
    deps = dvc_yaml["stages"]["maneuvers"]["deps"]
    dropped = "pipeline/shards.py"
    deps.remove(dropped)
    problems = check(REPO, dvc_yaml, params)
    assert problems and all(p.startswith(f"maneuvers: code dep missing: {dropped}")
                            for p in problems), problems


def test_a_dropped_param_and_an_extra_param_are_reported(repo_yaml: tuple[dict, dict]) -> None:
    dvc_yaml, params = copy.deepcopy(repo_yaml[0]), repo_yaml[1]
    pre = dvc_yaml["stages"]["preprocess"]["do"]["params"]
    pre.remove("preprocess.cross_dist")
    dvc_yaml["stages"]["evaluate"]["params"].append("loss")
    problems = check(REPO, dvc_yaml, params)
    expected = {f"preprocess@{s}: param not declared: preprocess.cross_dist"
                for s in ("train", "val", "test")}
    assert {p.split(" (read at")[0] for p in problems} == expected | {
        "evaluate: whole section loss declared but " + ", ".join(params["loss"]) + " never read"}


def test_an_unimported_code_dep_is_reported(repo_yaml: tuple[dict, dict]) -> None:
    dvc_yaml, params = copy.deepcopy(repo_yaml[0]), repo_yaml[1]
    dvc_yaml["stages"]["synth"]["deps"].append("train/model.py")
    assert check(REPO, dvc_yaml, params) == ["synth: code dep train/model.py never imported"]


def test_a_folder_with_unimported_files_is_reported(repo_yaml: tuple[dict, dict]) -> None:
    dvc_yaml, params = copy.deepcopy(repo_yaml[0]), repo_yaml[1]
    deps = dvc_yaml["stages"]["train"]["deps"]
    deps[:] = [d for d in deps if not d.startswith("train/")] + ["train"]
    assert check(REPO, dvc_yaml, params) == [
        "train: code dep train covers files never imported: train/curve.py, train/evaluate.py, "
        "train/figure.py, train/pretrain.py, train/submission.py"]


# --- the analysis itself, on a hand-written project with known answers ----------------------

_MINI = {
    "pyproject.toml": """
[project.scripts]
ssl-lanes = "pkg.cli:main"
[tool.setuptools]
package-dir = { "pkg" = "pkg", "pkg.sub" = "sub" }
""",
    "pkg/__init__.py": "",
    "pkg/cli.py": """
from .util import helper

def _cmd_a(args, params):
    from .sub.work import run
    p = params.synth
    run(p, params)
    return helper(params.data.root)

def _cmd_b(args, params):
    import pkg.sub.other
    return pkg.sub.other.go(params.evaluate)

def _cmd_c(args, params):
    import dataclasses
    task = params.pretext
    return dataclasses.asdict(getattr(params, task))

def _cmd_d(args, params):
    return getattr(params, args.section).seed

def build_parser(sub):
    a = sub.add_parser("a")
    a.set_defaults(func=_cmd_a)
    b = sub.add_parser("b")
    b.set_defaults(func=_cmd_b)
    c = sub.add_parser("c")
    c.set_defaults(func=_cmd_c)
    d = sub.add_parser("d")
    d.set_defaults(func=_cmd_d)
""",
    "pkg/util.py": "def helper(x):\n    return x\n",
    "sub/__init__.py": "",
    "sub/work.py": """
from dataclasses import dataclass, replace

@dataclass
class Job:
    name: str
    cfg: object

def run(p, params):
    from . import deep
    q = replace(p, seed=1)
    job = Job("x", q)
    deep.use(job)
    return params.pretext
""",
    "sub/deep.py": """
from typing import TYPE_CHECKING
if TYPE_CHECKING:
    from .other import go

def use(job):
    return job.cfg.profile, f"{job.name}"
""",
    "sub/other.py": """
import dataclasses

def go(e):
    return dataclasses.asdict(e)
""",
}


def test_analysis_on_a_known_project(tmp_path: Path) -> None:
    for rel, text in _MINI.items():
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / rel).write_text(text)
    modules = load_modules(tmp_path)
    assert stage_modules("a", modules, tmp_path) == {
        "pkg", "pkg.cli", "pkg.util", "pkg.sub", "pkg.sub.work", "pkg.sub.deep"}
    assert stage_modules("b", modules, tmp_path) == {
        "pkg", "pkg.cli", "pkg.util", "pkg.sub", "pkg.sub.other"}
    assert params_read("a", modules, tmp_path)[0] == {
        ("synth", "profile"), ("data", "root"), ("pretext", None)}
    assert params_read("b", modules, tmp_path)[0] == {("evaluate", None)}
    # getattr with a name derived from `pretext`: the task sections; with any other name: all.
    tasks = {(t, None) for t in PRETEXT_TASKS if t != "none"}
    assert params_read("c", modules, tmp_path)[0] == {("pretext", None)} | tasks
    assert params_read("d", modules, tmp_path)[0] == {
        (f.name, None) for f in dataclasses.fields(Params)}
