"""Robot descriptions: URDF files written for this project, loaded into `Robot` objects."""
from .loader import available_robots, load_robot, resolve_urdf
from .robot import CollisionShape, Robot

__all__ = ["CollisionShape", "Robot", "available_robots", "load_robot", "resolve_urdf"]
