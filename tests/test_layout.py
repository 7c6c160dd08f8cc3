"""The layout's rule, as the README states it: imports run one way, and no service package
imports another's internals (the task, which the actor and the learner both need, is its own
package)."""

from __future__ import annotations

import ast

from conftest import ROOT

# what each package may import of ours (itself always)
ALLOWED = {
    "protocol": set(),
    "services.acch": {"protocol"},
    "services.task": {"protocol", "services.acch"},
    "services.sim_actor": {"protocol", "services.acch", "services.task", "services.shared"},
    "services.learner": {"protocol", "services.acch", "services.task", "services.shared"},
    "services.router": {"protocol", "services.shared"},
    "services.topics": {"protocol", "services.shared"},
    "services.monitor": {"protocol", "services.acch", "services.task", "services.shared"},
}
SHARED = {p.stem for p in (ROOT / "services").glob("*.py")} - {"__init__", "train", "in_process", "cli"}


def package_of(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] == "protocol":
        return "protocol"
    if parts[0] != "services" or len(parts) < 2:
        return None
    return "services.shared" if parts[1] in SHARED else ".".join(parts[:2])


def imports(path) -> set[str]:
    found = set()
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            found |= {alias.name for alias in node.names}
        elif isinstance(node, ast.ImportFrom):
            if node.level:      # relative: inside its own package
                continue
            found.add(node.module or "")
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
