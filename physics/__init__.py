"""Arm dynamics in Warp (batched, differentiable) and signed distances to obstacles."""
from physics.dynamics import ArmDynamics

__all__ = ["ArmDynamics"]

try:  # written by another part of the project; keep `import physics` working without it
    from physics.distance import CylinderObstacle, signed_distance  # noqa: F401

    __all__ += ["CylinderObstacle", "signed_distance"]
except ImportError as exc:  # pragma: no cover - depends on the checkout state
    if getattr(exc, "name", None) not in ("physics.distance", "fcl"):
        raise
