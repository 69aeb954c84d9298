"""Tasks by name: ``make_task("peg2d", hole_x=0.8)``.

Entries are ``module:Class`` strings imported on first use, so listing or making one task does
not import the simulators of the others.
"""

from __future__ import annotations

from importlib import import_module

from gpskit.tasks.base import Task

#: Task name -> "module:Class".
TASKS: dict[str, str] = {
    "peg2d": "gpskit.tasks.peg:Peg2D",
    "peg3d": "gpskit.tasks.peg:Peg3D",
    "pointmass": "gpskit.tasks.toy:PointMass",
    "hole2d": "gpskit.tasks.hole:Hole2D",
    "hole3d": "gpskit.tasks.hole:Hole3D",
    "peg2d-starts": "gpskit.tasks.starts:Peg2DStarts",
    "peg3d-starts": "gpskit.tasks.starts:Peg3DStarts",
    "basket-in": "gpskit.tasks.basket:BasketIn",
    "basket-out": "gpskit.tasks.basket:BasketOut",
    "basket-in-via": "gpskit.tasks.basket:BasketInVia",
    "basket-out-via": "gpskit.tasks.basket:BasketOutVia",
}


def task_class(name: str) -> type[Task]:
    """The class registered as ``name``; ValueError listing the names for an unknown one."""
    if not isinstance(name, str) or name not in TASKS:
        raise ValueError(f"task: unknown name {name!r}; expected one of {sorted(TASKS)}")
    module, cls = TASKS[name].split(":")
    try:
        mod = import_module(module)
    except ModuleNotFoundError as err:
        if err.name != module:
            raise
        raise ValueError(f"task: {name!r} is registered as {TASKS[name]} but {module} is not available") from err
    return getattr(mod, cls)


def make_task(name: str, **kwargs) -> Task:
    """Build the task registered as ``name`` with its constructor's keyword arguments."""
    return task_class(name)(**kwargs)
