"""The package layout's rules: approxik imports no networking, coordinator and worker meet only in protocol, one
CLI module per console script and no import cycles between them."""
import ast
import os
import re
import subprocess
import sys

from conftest import ROOT, _env


def _imports(path):
    """Absolute names of the modules a source file imports (relative imports resolved)."""
    package = os.path.relpath(os.path.dirname(path), ROOT).replace(os.sep, ".")
    names = set()
    for node in ast.walk(ast.parse(open(path).read())):
        if isinstance(node, ast.Import):
            names.update(a.name for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = package.rsplit(".", node.level - 1)[0] if node.level > 1 else package
                base = f"{parent}.{base}" if base else parent
                names.update(f"{base}.{a.name}" for a in node.names)  # "from . import x" imports a module
            names.add(base)
    return names


def _sources(package):
    folder = os.path.join(ROOT, package)
    return [os.path.join(folder, f) for f in sorted(os.listdir(folder)) if f.endswith(".py")]


def test_approxik_imports_no_networking_and_no_service_package():
    code = ("import sys, approxik, approxik.analysis, approxik.ik_comparison; "
            "print(sorted({m.split('.')[0] for m in sys.modules} & "
            "{'zenoh', 'protocol', 'coordinator', 'worker', 'matplotlib'}))")
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, env=_env(), capture_output=True, text=True,
                         check=True, timeout=120)
    assert out.stdout.strip() == "[]"
    for path in _sources("approxik"):
        assert not {n.split(".")[0] for n in _imports(path)} & {"zenoh", "protocol", "coordinator", "worker"}, path


def test_coordinator_and_worker_meet_only_in_protocol():
    for package, other in (("coordinator", "worker"), ("worker", "coordinator")):
        for path in _sources(package):
            assert other not in {n.split(".")[0] for n in _imports(path)}, path


def test_one_cli_module_per_console_script_without_cycles():
    with open(os.path.join(ROOT, "pyproject.toml")) as f:
        text = f.read()
    section = text[text.index("[project.scripts]"):].split("\n\n")[0]
    scripts = dict(re.findall(r'^([\w-]+) = "([\w.]+):main"$', section, re.M))
    assert set(scripts) == {"approxik", "approxik-coordinator", "approxik-router", "approxik-worker"}
    modules = set(scripts.values())
    assert len(modules) == 4
    graph = {m: {n for n in _imports(os.path.join(ROOT, *m.split(".")) + ".py") if n in modules} for m in modules}

    def reaches(start, goal, seen=()):
        return any(n == goal or (n not in seen and reaches(n, goal, (*seen, n))) for n in graph[start])

    assert not any(reaches(m, m) for m in modules), graph


def _public_callables(obj, name):
    """(qualified name, function) of a public function, or of a class's public methods (inherited ones too)."""
    import inspect

    if inspect.isfunction(obj):
        return [(name, obj)]
    if not inspect.isclass(obj):
        return []
    out = []
    for klass in obj.__mro__:
        if klass is object or not klass.__module__.startswith("approxik"):
            continue
        for key, value in vars(klass).items():
            if key.startswith("_") and key != "__init__":
                continue
            if isinstance(value, property):
                value = value.fget
            if inspect.isfunction(value):
                out.append((f"{name}.{key}", value))
    return out


def test_the_public_api_is_annotated():
    # approxik.__all__ is typed throughout (mypy checks the annotations in `make lint`)
    import inspect

    import approxik

    missing = []
    for name in approxik.__all__:
        for qualname, fn in _public_callables(getattr(approxik, name), name):
            sig = inspect.signature(fn)
            for p in sig.parameters.values():
                if p.name not in ("self", "cls") and p.annotation is inspect.Parameter.empty:
                    missing.append(f"{qualname}({p.name})")
            if sig.return_annotation is inspect.Signature.empty:
                missing.append(f"{qualname} -> ?")
    assert not missing, missing
