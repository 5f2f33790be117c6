"""The architecture as rules a test can check: no import cycles, layers that import only downwards,
and a core that imports without ROS (``docs/architecture.md`` states the same rules for people)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
SRC = ROOT / "ros2_ws" / "src"
PACKAGES = ("vkd_env", "vkd_policy", "vkd_train")

#: Modules that are ROS adapters and may import rclpy when imported. Every other module of the
#: three packages must import with rclpy unavailable.
ROS_MODULES = {"vkd_env.env_node", "vkd_env.camera_node", "vkd_env.spin", "vkd_env.topics", "vkd_env.images",
               "vkd_policy.head_node", "vkd_train.nodes.player", "vkd_train.nodes.recorder"}

#: Which layer may import which (a layer is a package or a vkd_train subpackage). Downwards only.
LAYERS = {
    "vkd_env": {"vkd_env"},
    "vkd_policy": {"vkd_env", "vkd_policy"},
    "vkd_train.bags": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.launch"},
    "vkd_train.launch": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.launch"},
    "vkd_train.learn": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.launch", "vkd_train.learn"},
    "vkd_train.nodes": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.nodes"},
    "vkd_train.bench": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.launch", "vkd_train.learn",
                        "vkd_train.bench"},
    "vkd_train.cli": {"vkd_env", "vkd_policy", "vkd_train.bags", "vkd_train.launch", "vkd_train.learn",
                      "vkd_train.bench", "vkd_train.cli"},
    "vkd_train": {"vkd_train", "vkd_train.bags"},  # the package itself and its old-path aliases
}


def module_files(root: Path = SRC) -> dict[str, Path]:
    """Every module of the three packages, by dotted name."""
    found = {}
    for pkg in PACKAGES:
        for path in sorted((root / pkg / pkg).rglob("*.py")):
            parts = list(path.relative_to(root / pkg).with_suffix("").parts)
            if parts[-1] == "__init__":
                parts.pop()
            found[".".join(parts)] = path
    return found


#: Calls that import the module their first argument names (``_target("pkg.mod:func")`` is the CLI's).
IMPORT_CALLS = {"import_module", "__import__", "_target"}


def _named_module(arg: ast.expr) -> str | None:
    """The module a string argument names: ``"a.b"``, ``"a.b:func"``, or an f-string starting ``"a.b:"``."""
    if isinstance(arg, ast.Constant) and isinstance(arg.value, str):
        return arg.value.split(":")[0]
    if isinstance(arg, ast.JoinedStr) and arg.values and isinstance(arg.values[0], ast.Constant):
        head = str(arg.values[0].value)
        return head.split(":")[0] if ":" in head else None
    return None


def imports_of(name: str, path: Path, modules: dict[str, Path]) -> set[str]:
    """The project modules that ``name`` imports anywhere in its body: import statements (lazy ones
    too) and calls that import by name (``importlib.import_module("...")``, ``__import__``, the CLI's
    ``_target("module:function")``)."""
    is_pkg = path.name == "__init__.py"
    out = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Call) and node.args:
            func = node.func.attr if isinstance(node.func, ast.Attribute) else getattr(node.func, "id", None)
            target = _named_module(node.args[0]) if func in IMPORT_CALLS else None
            targets = [target] if target else []
        elif isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = name.split(".")[: len(name.split(".")) - node.level + (1 if is_pkg else 0)]
                base = ".".join(anchor + ([base] if base else []))
            # `from pkg import sub` imports the submodule pkg.sub where there is one, else pkg itself
            targets = [f"{base}.{a.name}" if f"{base}.{a.name}" in modules else base for a in node.names]
        else:
            continue
        for target in targets:
            while target and target not in modules:  # `import a.b.c` of a non-module attribute path
                target = target.rpartition(".")[0]
            if target and target != name:
                out.add(target)
    return out


def import_graph(root: Path = SRC) -> dict[str, set[str]]:
    modules = module_files(root)
    return {name: imports_of(name, path, modules) for name, path in modules.items()}


def cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components with more than one module (Tarjan), each sorted."""
    index: dict[str, int] = {}
    low: dict[str, int] = {}
    stack: list[str] = []
    on_stack: set[str] = set()
    found: list[list[str]] = []

    def visit(v: str) -> None:
        index[v] = low[v] = len(index)
        stack.append(v)
        on_stack.add(v)
        for w in graph.get(v, ()):
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on_stack:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            component = []
            while True:
                w = stack.pop()
                on_stack.discard(w)
                component.append(w)
                if w == v:
                    break
            if len(component) > 1:
                found.append(sorted(component))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return found


def layer_of(module: str) -> str:
    parts = module.split(".")
    if parts[0] == "vkd_train" and len(parts) > 1 and f"vkd_train.{parts[1]}" in LAYERS:
        return f"vkd_train.{parts[1]}"
    return parts[0]


def test_the_import_walker_sees_lazy_relative_and_from_imports(tmp_path):
    pkg = tmp_path / "vkd_env" / "vkd_env"
    pkg.mkdir(parents=True)
    (pkg / "__init__.py").write_text("from vkd_env.a import x\n")
    (pkg / "a.py").write_text("def f():\n    from . import b\n")
    (pkg / "b.py").write_text("import vkd_env.a\n")
    (pkg / "c.py").write_text("import importlib\nimportlib.import_module('vkd_env.a')\n__import__('vkd_env.b')\n"
                              "_target(f'vkd_env.errors:{x}')\n")
    (pkg / "errors.py").write_text("")
    for other in PACKAGES[1:]:
        (tmp_path / other / other).mkdir(parents=True)
    graph = import_graph(tmp_path)
    assert graph["vkd_env.a"] == {"vkd_env.b"} and graph["vkd_env.b"] == {"vkd_env.a"}
    assert graph["vkd_env.c"] == {"vkd_env.a", "vkd_env.b", "vkd_env.errors"}
    assert cycles(graph) == [["vkd_env.a", "vkd_env.b"]]


def test_no_import_cycles_in_the_three_packages():
    assert cycles(import_graph()) == []


def test_layers_import_only_downwards():
    wrong = [f"{m} -> {t}" for m, targets in import_graph().items() for t in sorted(targets)
             if layer_of(t) not in LAYERS[layer_of(m)]]
    assert wrong == []


def test_every_vkd_train_module_lives_in_a_role_subpackage():
    loose = [m for m in module_files() if m.startswith("vkd_train.") and m.count(".") == 1
             and m not in {"vkd_train.dataset"}  # the kept old import path
             and m.split(".")[1] not in {k.split(".")[1] for k in LAYERS if "." in k}]
    assert loose == []


BLOCK_ROS = """
import importlib, sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "rclpy" or name.startswith("rclpy."):
            raise ImportError("rclpy blocked by the ROS-free test")
sys.meta_path.insert(0, Block())
failed = []
for name in sys.argv[1:]:
    try:
        importlib.import_module(name)
    except Exception as error:
        failed.append(f"{name}: {type(error).__name__}: {error}")
if "rclpy" in sys.modules:
    failed.append("rclpy ended up imported")
print("\\n".join(failed))
sys.exit(1 if failed else 0)
"""


def test_every_non_node_module_imports_without_rclpy():
    core = sorted(m for m in set(module_files()) - ROS_MODULES if not m.endswith(".__main__"))  # scripts
    assert "vkd_train.bags.dataset" in core and "vkd_policy.heads" in core and "vkd_env.contract" in core
    done = subprocess.run([sys.executable, "-c", BLOCK_ROS, *core], capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout + done.stderr


def test_the_ros_free_check_fails_on_a_module_that_imports_rclpy():
    done = subprocess.run([sys.executable, "-c", BLOCK_ROS, "vkd_env.topics"], capture_output=True, text=True,
                          timeout=120)
    assert done.returncode == 1 and "rclpy blocked" in done.stdout


@pytest.mark.parametrize("old, new", [("vkd_train.dataset", "vkd_train.bags.dataset")])
def test_old_public_import_paths_still_work(old, new):
    import importlib

    old_mod, new_mod = importlib.import_module(old), importlib.import_module(new)
    assert old_mod.load is new_mod.load and old_mod.read_bag is new_mod.read_bag
