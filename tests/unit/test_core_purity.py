"""The pure core (``mission_service/core``) does no I/O, reads no clock, starts no thread.

Checked on each module's syntax tree (``ast``), so that a function never called by a test is
checked too:

- imports: no module of FORBIDDEN_MODULES (sockets, threads and processes, clocks, files and
  the OS, the network stacks, global randomness, logging) and, from the project, only
  ``mission_service.core.*``, ``mission_service.types`` and ``mission_service.errors`` (never
  ``mission_service.config`` or ``mission_service.adapters``: parameters come in as values);
  ``importlib`` / ``__import__`` are forbidden too, so the list cannot be dodged;
- calls: no ``open``, ``print``, ``input``, ``eval``, ``exec``, ``breakpoint``, no numpy file
  I/O (``np.load``, ``np.save``...), no path I/O methods (``.read_text``, ``.write_bytes``...),
  no legacy global numpy RNG (``np.random.rand``, ``np.random.seed``...; a seeded
  ``np.random.default_rng(seed)`` is pure);
- no ``global`` statement (no module state changed at run time).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

CORE = Path(__file__).resolve().parents[2] / "mission_service" / "core"
MODULES = sorted(CORE.glob("*.py"))

FORBIDDEN_MODULES = frozenset(
    {
        "socket",
        "socketserver",
        "select",
        "selectors",
        "ssl",
        "http",
        "urllib",
        "asyncio",
        "threading",
        "_thread",
        "multiprocessing",
        "concurrent",
        "subprocess",
        "signal",
        "time",
        "datetime",
        "os",
        "sys",
        "io",
        "pathlib",
        "shutil",
        "tempfile",
        "glob",
        "fcntl",
        "mmap",
        "pickle",
        "shelve",
        "sqlite3",
        "csv",
        "tomllib",
        "logging",
        "random",
        "secrets",
        "uuid",
        "importlib",
        "zenoh",
        "pymavlink",
        "matplotlib",
    }
)
ALLOWED_PROJECT = ("mission_service.core", "mission_service.types", "mission_service.errors")
FORBIDDEN_CALLS = frozenset({"open", "print", "input", "eval", "exec", "breakpoint", "__import__"})
NUMPY_FILE_IO = frozenset(
    {"load", "save", "savez", "savez_compressed", "savetxt", "loadtxt", "genfromtxt", "fromfile"}
)
PATH_IO_METHODS = frozenset(
    {"read_text", "write_text", "read_bytes", "write_bytes", "tofile", "unlink", "mkdir"}
)
PURE_NUMPY_RANDOM = frozenset({"default_rng", "Generator", "PCG64", "SeedSequence"})


def _imported(tree: ast.Module) -> list[tuple[int, str]]:
    out: list[tuple[int, str]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            out.extend((node.lineno, a.name) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:  # relative: inside mission_service.core
                out.append((node.lineno, "mission_service.core." + (node.module or "")))
            else:
                out.append((node.lineno, node.module or ""))
    return out


def _dotted(node: ast.expr) -> str:
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        return f"{_dotted(node.value)}.{node.attr}"
    return "?"


def _import_allowed(name: str) -> bool:
    top = name.split(".")[0]
    if top in FORBIDDEN_MODULES:
        return False
    return top != "mission_service" or any(
        name == p or name.startswith(p + ".") for p in ALLOWED_PROJECT
    )


def _call_problem(node: ast.Call) -> str | None:
    func = _dotted(node.func)
    last = func.rsplit(".", 1)[-1]
    if isinstance(node.func, ast.Name) and func in FORBIDDEN_CALLS:
        return f"calls {func}()"
    if func.startswith(("np.", "numpy.")) and func.count(".") == 1 and last in NUMPY_FILE_IO:
        return f"calls {func}()"
    if isinstance(node.func, ast.Attribute) and last in PATH_IO_METHODS:
        return f"calls .{last}()"
    if func.startswith(("np.random.", "numpy.random.")) and last not in PURE_NUMPY_RANDOM:
        return f"calls {func}() (global RNG)"
    return None


def _problems(source: str) -> list[str]:
    tree = ast.parse(source)
    problems = [
        f"line {line}: imports {name}"
        for line, name in _imported(tree)
        if not _import_allowed(name)
    ]
    for node in ast.walk(tree):
        if isinstance(node, ast.Global):
            problems.append(f"line {node.lineno}: global {', '.join(node.names)}")
        elif isinstance(node, ast.Call) and (problem := _call_problem(node)) is not None:
            problems.append(f"line {node.lineno}: {problem}")
    return problems


def test_there_are_core_modules() -> None:
    names = {m.stem for m in MODULES}
    assert {"terrain", "mission", "profiles", "metrics", "grid_planner", "mpc"} <= names


@pytest.mark.parametrize("module", MODULES, ids=lambda p: p.stem)
def test_core_module_is_pure(module: Path) -> None:
    assert _problems(module.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize(
    "snippet",
    [
        "import socket",
        "import os.path",
        "from time import monotonic",
        "from threading import Thread",
        "import zenoh",
        "from pymavlink import mavutil",
        "from mission_service.adapters.frames import enu_to_ned",
        "from mission_service import adapters",
        "import mission_service.service",
        "from mission_service.config import Config",
        "from pathlib import Path",
        "import importlib",
        "def f():\n    return open('x')",
        "def f(p):\n    return p.read_text()",
        "import numpy as np\nx = np.load('a.npy')",
        "import numpy as np\nx = np.random.rand(3)",
        "def f():\n    global X\n    X = 1",
        "def f():\n    print('hello')",
    ],
)
def test_the_checker_catches_each_kind(snippet: str) -> None:
    assert _problems(snippet) != []


@pytest.mark.parametrize(
    "snippet",
    [
        "import numpy as np\nrng = np.random.default_rng(3)",
        "from mission_service.core.terrain import Terrain",
        "from mission_service.types import FloatArray",
        "from . import terrain",
        "import math\nimport scipy.sparse as sp",
    ],
)
def test_the_checker_accepts_pure_code(snippet: str) -> None:
    assert _problems(snippet) == []


# ----------------------------------------------------------------------------- the stub

STUB = CORE.parents[1] / "sitl_stub"
STUB_MODULES = sorted(STUB.glob("*.py"))


def _service_imports(source: str) -> list[str]:
    """Every import of ``mission_service`` in a stub module: absolute, relative out of
    ``sitl_stub`` (``from .. import``), or dynamic (``importlib``, ``__import__``)."""
    found: list[str] = []
    for node in ast.walk(ast.parse(source)):
        names: list[str] = []
        if isinstance(node, ast.Import):
            names = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            names = [node.module or ""] if node.level <= 1 else ["(out of sitl_stub)"]
        elif isinstance(node, ast.Call) and _dotted(node.func) == "__import__":
            names = ["__import__"]
        found += [
            f"line {node.lineno}: imports {n}"
            for n in names
            if n.split(".")[0]
            in ("mission_service", "importlib", "__import__", "(out of sitl_stub)")
        ]
    return found


def test_there_are_stub_modules() -> None:
    assert {"autopilot", "cli", "dynamics", "link", "terrain", "signing", "geodesy"} <= {
        m.stem for m in STUB_MODULES
    }


@pytest.mark.parametrize("module", STUB_MODULES, ids=lambda p: p.stem)
def test_the_stub_imports_nothing_of_the_service(module: Path) -> None:
    """The plant is independent: its terrain, signing and geodesy are its own."""
    assert _service_imports(module.read_text(encoding="utf-8")) == []


@pytest.mark.parametrize(
    "snippet",
    [
        "from mission_service.adapters.signing import load_key",
        "import mission_service.core.terrain",
        "from mission_service import errors",
        "def f():\n    from mission_service.errors import InputError",
        "from .. import mission_service",
        "import importlib\nm = importlib.import_module('mission_service')",
        "m = __import__('mission_service')",
    ],
)
def test_the_stub_checker_catches_service_imports(snippet: str) -> None:
    assert _service_imports(snippet) != []


def test_the_stub_checker_accepts_the_stubs_own_imports() -> None:
    assert _service_imports("from sitl_stub.terrain import read_terrain\nfrom . import link") == []
