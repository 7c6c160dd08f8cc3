"""The layout's rule, as the README states it: imports run one way, from the wiring down to
``protocol``; no service package imports another's internals (the task, which the actor and the
learner both need, is its own package; the simulated world and the env are below the actor, so
the evaluation, the benchmarks and a real cell's driver take them without the actor service);
and no package's modules import each other in a circle."""

from __future__ import annotations

import ast

from conftest import ROOT

# what each package may import of ours (itself always)
ALLOWED = {
    "protocol": set(),
    "services.acch": {"protocol"},
    "services.task": {"protocol", "services.acch"},
    "services.servo": set(),            # images and frames in, commands out: no simulator, no service
    "services.world": {"protocol", "services.acch", "services.shared"},
    "services.env": {"protocol", "services.acch", "services.task", "services.world", "services.servo",
                     "services.shared"},
    "services.ros2": {"services.shared"},  # ROS 2's messages and rmw_zenoh's wire: nothing of the project's own
    "services.records": {"services.ros2", "services.world", "services.shared"},   # MCAP and Rerun
    "services.sim_actor": {"protocol", "services.acch", "services.task", "services.world", "services.servo",
                           "services.env", "services.records", "services.shared"},
    "services.learner": {"protocol", "services.acch", "services.task", "services.shared"},
    "services.router": {"protocol", "services.shared"},
    "services.topics": {"protocol", "services.shared"},
    "services.monitor": {"protocol", "services.acch", "services.task", "services.records", "services.shared"},
    # the wiring of `acch-servo eval`: the world and the env, never the actor service
    "services.evaluation": {"protocol", "services.acch", "services.task", "services.world", "services.servo",
                            "services.env", "services.learner", "services.records", "services.shared"},
    # a cell to drive (ROS 2 or a driver) and the simulated one dressed as a robot: the world, the env and
    # the evaluation's controller, never the actor service
    "services.cell": {"protocol", "services.acch", "services.task", "services.world", "services.servo", "services.env",
                      "services.learner", "services.evaluation", "services.ros2", "services.records",
                      "services.shared"},
}
SHARED = {p.stem for p in (ROOT / "services").glob("*.py")} - {"__init__", "train", "in_process", "cli"}


def package_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "protocol":
        return "protocol"
    if parts[0] != "services" or len(parts) < 2:
        return None
    return "services.shared" if parts[1] in SHARED else ".".join(parts[:2])


def imports(path, relative: bool = False) -> set[str]:
    """The modules ``path`` imports (absolute names); ``relative``: its relative imports too,
    resolved against its own package."""
    found = set()
    package = ".".join(path.relative_to(ROOT).with_suffix("").parts[:-1])
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:      # relative: inside its own package
                if relative:
                    base = ".".join(package.split(".")[:len(package.split(".")) - node.level + 1])
                    found |= ({f"{base}.{node.module}"} if node.module else {f"{base}.{a.name}" for a in node.names})
                continue
            found.add(node.module or "")
            found |= {f"{node.module}.{alias.name}" for alias in node.names}   # from package import module
    return found


def test_imports_run_one_way_and_no_service_imports_another():
    wrong = []
    for package, allowed in ALLOWED.items():
        folder = ROOT.joinpath(*package.split("."))
        for path in sorted(folder.rglob("*.py")):
            if path.name == "__main__.py":   # ``python -m`` entry points: the command line's wiring
                continue
            for module in imports(path):
                target = package_of(module)
                if target is not None and target != package and target not in allowed:
                    wrong.append(f"{path.relative_to(ROOT)} imports {module}")
    assert not wrong, "imports against the layout's rule (README, Layout):\n" + "\n".join(wrong)


def test_no_package_imports_itself_in_a_circle():
    """Inside each package (``services.world`` above all: physics, cell, objects and the
    built-in objects once imported each other round), the modules' imports form no circle."""
    circles = []
    for package in ALLOWED:
        folder = ROOT.joinpath(*package.split("."))
        modules = {f"{package}.{p.stem}": p for p in folder.glob("*.py") if p.stem != "__init__"}
        graph = {m: {i for i in imports(p, relative=True) if i in modules and i != m} for m, p in modules.items()}
        state: dict[str, int] = {}

        def visit(module, path):
            state[module] = 1
            for other in sorted(graph[module]):
                if state.get(other) == 1:
                    circles.append(" -> ".join([*path[path.index(other):], other]))
                elif other not in state:
                    visit(other, [*path, other])
            state[module] = 2

        for module in sorted(graph):
            if module not in state:
                visit(module, [module])
    assert not circles, "modules importing each other in a circle:\n" + "\n".join(circles)
