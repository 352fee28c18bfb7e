"""Task plugins, registered by name: the physics of one pushing system each.

Built in: ``box_rotation`` (the paper's yaw-only box) and ``planar_push`` (a box sliding
and turning on a table). A third-party package adds its own task without editing this
repository by declaring an entry point in the ``bilevel.tasks`` group::

    [project.entry-points."bilevel.tasks"]
    my_task = "my_package.module:MyTask"

where ``MyTask`` subclasses :class:`bilevel.tasks.base.Task` (see its docstring for what
a task supplies) and sets ``Table`` to the pydantic schema of its ``[task]`` keys.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

from bilevel.errors import ConfigError, PluginNotFound
from bilevel.registry import Registry
from bilevel.tasks.base import StateLayout, StepData, Task, TaskTable
from bilevel.tasks.box_rotation import BoxRotation
from bilevel.tasks.planar_push import PlanarPush

__all__ = ["StateLayout", "StepData", "Task", "TaskTable", "get_task_class", "make_task",
           "registry"]

registry: Registry[type[Task]] = Registry(
    "task", "bilevel.tasks", lambda name, avail: PluginNotFound("task", name, avail)
)
registry.register("box_rotation", BoxRotation)
registry.register("planar_push", PlanarPush)


def get_task_class(name: str) -> type[Task]:
    """The class registered as ``name``; an unknown name lists the registered ones."""
    cls = registry.get(name)
    if not (isinstance(cls, type) and issubclass(cls, Task)):
        raise ConfigError("task.name", f"task {name!r} is not a bilevel.tasks.Task: {cls!r}")
    return cls


def make_task(table: Mapping[str, Any] | TaskTable, contact_model: Any) -> Task:
    """Build the task named by ``table["name"]`` from its validated ``[task]`` table."""
    if isinstance(table, TaskTable):
        data = table.model_dump()
    else:
        data = dict(table)
    cls = get_task_class(data.get("name", "box_rotation"))
    validated = table if isinstance(table, cls.Table) else cls.Table.model_validate(data)
    return cls(validated, contact_model)
