"""Algorithm 1 stays readable in one place: `dgps.algo.mdgps` holds the algorithm and its steps
only, and `iteration` is short and calls the steps by name, in the paper's order, each marked
with its step number."""
import ast
import inspect
import re
from pathlib import Path

import dgps.algo.mdgps as mdgps

# (the call in `iteration`, the mark on its line or on the `with timer(...)` line above it), in order
STEPS = [
    ("collect", "steps 3-4"),
    ("fit_pbar", "step 5"),
    ("fit_good_bad", "step 6"),
    ("adjust_step", "step 7"),
    ("relative_reference", "step 6's g, b re-centred"),
    ("solve_local", "step 8"),
    ("next_collect_beside", "iteration k+1's steps 3-4"),
    ("supervised_update", "step 9"),
    ("sample_global", "step 10"),
    ("iteration_metrics", None),
]


def _body_lines():
    src = inspect.getsource(mdgps.iteration)
    return src.split('"""', 2)[2].splitlines()  # after the docstring


def test_iteration_is_short_and_names_the_steps():
    lines = _body_lines()
    code = [ln for ln in lines if ln.strip() and not ln.strip().startswith("#")]
    assert len(code) < 40, f"iteration's body has {len(code)} lines: move the new work into a step function"
    at = 0  # each step is called after the one before it (steps 9-10 after the execution block opens)
    for name, mark in STEPS:
        found = [i for i, ln in enumerate(lines) if i >= at and re.search(rf"(?<!\w){name}\(", ln)]
        assert found, f"iteration no longer calls {name} (after the steps before it): Algorithm 1's order"
        at = found[0]
        if mark is not None:
            near = lines[at] + " " + (lines[at - 1] if at else "")
            assert mark in near, f"Algorithm 1's {mark} is not marked where iteration calls {name}"
    # the steps run as calls in iteration's body, not as a function handed to the execution strategy
    assert not re.search(r"^\s*def ", "\n".join(lines), re.M), "iteration defines a function: make it a step"
    assert "lambda" not in "\n".join(code), "iteration builds a lambda: make it a step"


def test_the_module_holds_the_algorithm_only():
    path = Path(mdgps.__file__)
    n = len(path.read_text().splitlines())
    assert n <= 300, f"dgps/algo/mdgps.py has {n} lines: move what is not Algorithm 1 or a step out of it"
    tree = ast.parse(path.read_text())
    top = {node.name for node in tree.body if isinstance(node, (ast.FunctionDef, ast.ClassDef))}
    assert "__getattr__" not in top, "dgps.algo.mdgps re-exports names: import them from where they are defined"
    steps = {name for name, _ in STEPS} - {"next_collect_beside", "iteration_metrics"}
    assert {"initial_state", "iteration"} | steps <= top, sorted(steps - top)
    # its neighbours hold the rest: the components, the execution strategies, the sampling helpers
    moved = {"Components", "build", "SerialExecution", "OverlappedExecution", "execution_for", "supervised_worker",
             "sample_local", "sample_policy", "noisy_policy_rollouts", "final_distance", "laplace_costs",
             "PhaseTimer"}
    assert not moved & top, f"defined in dgps.algo.mdgps again: {sorted(moved & top)}"
