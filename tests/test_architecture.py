"""Algorithm 1 stays readable in one place: `dgps.algo.mdgps.iteration` is short and calls the steps by name."""
import inspect
import re

import dgps.algo.mdgps as mdgps


def test_iteration_is_short_and_names_the_steps():
    src = inspect.getsource(mdgps.iteration)
    body = src.split('"""', 2)[2]  # after the docstring
    lines = [ln for ln in body.splitlines() if ln.strip() and not ln.strip().startswith("#")]
    assert len(lines) < 40, f"iteration's body has {len(lines)} lines: move the new work into a step function"
    steps = ["collect", "fit_pbar", "fit_good_bad", "adjust_step", "solve_local", "supervised_update",
             "sample_global", "beside_next_collect", "iteration_metrics"]
    calls = [s for s in steps if re.search(rf"\b{s}\(", body)]
    assert calls == steps, f"iteration no longer calls {sorted(set(steps) - set(calls))}"
    order = [body.index(f"{s}(") for s in steps[:5]]
    assert order == sorted(order), "steps 3-8 out of Algorithm 1's order"
    for step in range(3, 11):
        assert f"step {step}" in body or f"steps {step}" in body or (step == 4 and "steps 3-4" in body) \
            or (step == 10 and "steps 9-10" in body), f"Algorithm 1's step {step} is not marked in iteration"
