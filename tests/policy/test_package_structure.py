"""The package's import graph has no cycles, between modules and between its sub-packages (lazy imports
inside functions and TYPE_CHECKING count)."""

from __future__ import annotations

import ast
from pathlib import Path

import lerobot_fbwm

PACKAGE_DIR = Path(lerobot_fbwm.__file__).parent
# The one allowed back edge: bridge.py is copied alone to the robot (standard library + pyzmq), so its
# optional simulated backend, which needs the full install, lives in a module that subclasses its
# Backend and is imported lazily, only for --backend=sim.
OPTIONAL_EXTENSIONS = {("lerobot_fbwm.robot.bridge", "lerobot_fbwm.robot.sim_backend")}


def _module_name(path: Path) -> str:
    parts = path.relative_to(PACKAGE_DIR.parent).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def import_graph() -> dict[str, set[str]]:
    modules = {_module_name(p): p for p in PACKAGE_DIR.rglob("*.py")}
    graph: dict[str, set[str]] = {}
    for name, path in modules.items():
        targets = set()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
                candidates = [node.module, *(f"{node.module}.{alias.name}" for alias in node.names)]
            elif isinstance(node, ast.Import):
                candidates = [alias.name for alias in node.names]
            else:
                continue
            targets |= {c for c in candidates if c in modules and c != name}
        # A package's __init__ re-exporting its modules is not a dependency of those modules on it.
        graph[name] = {
            t for t in targets if not name.startswith(t + ".") and (name, t) not in OPTIONAL_EXTENSIONS
        }
    return graph


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node: str) -> list[str] | None:
        state[node] = 1
        stack.append(node)
        for nxt in sorted(graph.get(node, ())):
            if state.get(nxt) == 1:
                return stack[stack.index(nxt) :] + [nxt]
            if nxt not in state and (cycle := visit(nxt)):
                return cycle
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state and (cycle := visit(node)):
            return cycle
    return None


def test_the_cycle_finder_finds_a_cycle():
    assert find_cycle({"a": {"b"}, "b": {"c"}, "c": {"a"}}) == ["a", "b", "c", "a"]
    assert find_cycle({"a": {"b"}, "b": set()}) is None


def test_package_imports_have_no_cycle():
    graph = import_graph()
    assert "lerobot_fbwm.policy.calibration" in graph["lerobot_fbwm.policy.modeling_fbwm"]
    assert find_cycle(graph) is None, find_cycle(graph)


def package_of(module: str) -> str:
    """The role a module belongs to: its sub-package under ``lerobot_fbwm`` (``lerobot_fbwm.policy``,
    ``lerobot_fbwm.bench`` for ``bench.studies.oracle`` too); the root ``__init__`` is ``lerobot_fbwm``."""
    return ".".join(module.split(".")[:2])


def package_graph(graph: dict[str, set[str]]) -> dict[str, set[str]]:
    """Sub-package -> the sub-packages its modules import. The root ``__init__`` is left out: it imports
    the sub-packages that register configs with LeRobot and is the plugin's entry point, which nothing in
    the package imports."""
    packages: dict[str, set[str]] = {}
    for module, targets in graph.items():
        if module == PACKAGE_DIR.name:
            continue
        source = package_of(module)
        packages.setdefault(source, set()).update(package_of(t) for t in targets if package_of(t) != source)
    return packages


def test_package_of_groups_modules_by_sub_package():
    assert package_of("lerobot_fbwm.bench.pipeline") == "lerobot_fbwm.bench"
    assert package_of("lerobot_fbwm.bench.studies.oracle") == "lerobot_fbwm.bench"
    assert package_of("lerobot_fbwm.sim.rollouts") == "lerobot_fbwm.sim"
    cyclic = {
        "lerobot_fbwm.bench.a": {"lerobot_fbwm.scripts.b"},
        "lerobot_fbwm.scripts.b": {"lerobot_fbwm.bench.c"},
    }
    assert find_cycle(package_graph(cyclic)) == [
        "lerobot_fbwm.bench",
        "lerobot_fbwm.scripts",
        "lerobot_fbwm.bench",
    ]


# The layout by role: what each sub-package may import. The policy (what a LeRobot user installs) imports
# no sim, robot, bench or command-line code; the sims import the policy only for rollouts of it; the robot
# side may drive the simulated arm; the bench (the researcher's harness) and the command-line tools sit on
# top. ``extras`` names a missing optional install and imports nothing of the package.
ALLOWED_IMPORTS = {
    "lerobot_fbwm.extras": set(),
    "lerobot_fbwm.policy": {"lerobot_fbwm.extras"},
    "lerobot_fbwm.sim": {"lerobot_fbwm.extras", "lerobot_fbwm.policy"},
    "lerobot_fbwm.robot": {"lerobot_fbwm.extras", "lerobot_fbwm.policy", "lerobot_fbwm.sim"},
    "lerobot_fbwm.bench": {"lerobot_fbwm.extras", "lerobot_fbwm.policy", "lerobot_fbwm.sim"},
    "lerobot_fbwm.scripts": {
        "lerobot_fbwm.extras",
        "lerobot_fbwm.policy",
        "lerobot_fbwm.sim",
        "lerobot_fbwm.bench",
    },
    "lerobot_fbwm._plugin": set(),
}


def test_each_role_imports_only_what_its_layer_allows():
    packages = package_graph(import_graph())
    assert set(packages) <= set(ALLOWED_IMPORTS), set(packages) - set(ALLOWED_IMPORTS)
    for package, imported in packages.items():
        assert imported <= ALLOWED_IMPORTS[package], (package, imported - ALLOWED_IMPORTS[package])
    assert find_cycle(packages) is None, find_cycle(packages)


def test_the_layer_check_catches_a_policy_module_that_imports_the_bench():
    graph = {"lerobot_fbwm.policy.guidance": {"lerobot_fbwm.bench.studies.oracle"}}
    imported = package_graph(graph)["lerobot_fbwm.policy"]
    assert not imported <= ALLOWED_IMPORTS["lerobot_fbwm.policy"]


def test_the_wheel_holds_the_plugin_and_not_the_soak_harness():
    import tomllib

    pyproject = tomllib.loads((PACKAGE_DIR.parent / "pyproject.toml").read_text())
    declared = set(pyproject["tool"]["setuptools"]["packages"])
    on_disk = {
        _module_name(init)
        for init in PACKAGE_DIR.rglob("__init__.py")
        if init.parent.name != "_plugin"  # installed as lerobot_policy_fbwm (package-dir)
    }
    assert on_disk <= declared, on_disk - declared
    # The soak harness monkeypatches LeRobot classes: it runs from a checkout (tools/soak), never installed.
    assert not (PACKAGE_DIR / "soak").exists()
    assert not any(name.startswith("tools") or name.endswith(".soak") for name in declared)
    assert (PACKAGE_DIR.parent / "tools" / "soak" / "runner.py").exists()
