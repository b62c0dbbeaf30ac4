"""The project's dynamics models, task and simulator satisfy the protocols of dgps.algo.interfaces."""
import pytest
import torch

from dgps.dynamics.analytic import AnalyticDynamics
from dgps.dynamics.fitted import FittedDynamics, fitted_config
from dgps.dynamics.joint_lift import JointSpaceFittedDynamics
from dgps.dynamics.numdiff import NumDiffDynamics
from dgps.algo.interfaces import DynamicsModel, Simulator, Task, WarpSimulator, missing_members, protocol_members
from dgps.algo.components import build
from tests.loop_helpers import small_config


@pytest.fixture(scope="module")
def comp():
    return build(small_config("horizon=6", "samples=2"))


def test_components_satisfy_the_protocols(comp):
    assert isinstance(comp.task, Task), missing_members(comp.task, Task)
    assert isinstance(comp.sim, Simulator) and isinstance(comp.sim, WarpSimulator), missing_members(comp.sim, WarpSimulator)
    assert isinstance(comp.dynamics_model, DynamicsModel)


def test_every_dynamics_model_satisfies_the_protocol(comp):
    jac = lambda q, qd, c: comp.task.state_jacobian(q, qd, c)  # noqa: E731
    n, ids = comp.robot.n_joints, comp.train_ids
    fitted = FittedDynamics(fitted_config(n_clusters=2, em_iters=2))
    models = [fitted, JointSpaceFittedDynamics(fitted, jac, n, ids), AnalyticDynamics(comp.sim, jac, n, ids),
              NumDiffDynamics(comp.sim, jac, n, ids)]
    for m in models:
        assert isinstance(m, DynamicsModel), (type(m).__name__, missing_members(m, DynamicsModel))


def test_protocols_declare_what_the_loop_uses_and_refuse_what_lacks_it():
    assert {"update", "state_dict", "load_state_dict", "info"} <= set(protocol_members(DynamicsModel))
    assert {"step", "linearize", "ee_pose", "device", "dtype"} <= set(protocol_members(Simulator))
    assert {"state", "state_jacobian", "conditions", "n_train", "cost"} <= set(protocol_members(Task))
    assert set(protocol_members(Simulator)) < set(protocol_members(WarpSimulator))

    class NoInfo:
        def update(self, samples): ...
        def state_dict(self): return {}
        def load_state_dict(self, state): ...

    assert not isinstance(NoInfo(), DynamicsModel) and missing_members(NoInfo(), DynamicsModel) == ["info"]
    assert not isinstance(torch.zeros(1), Simulator)
