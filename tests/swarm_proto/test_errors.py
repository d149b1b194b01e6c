"""One root exception (issue 9): every exception class the project's packages define derives from
`swarm_proto.errors.SwarmError`. The modules are walked and imported, not listed by hand, so a new
exception anywhere in the packages is checked the day it is written."""

from __future__ import annotations

import importlib
import inspect
import pkgutil
from types import ModuleType

import pytest

from swarm_proto.errors import SwarmError, UserError

PACKAGES = ("swarm_proto", "sitl_core", "fmu_gateway", "sim_bridge", "companion", "swarm_sitl")
# mavgen's output (the mesh dialect's MAVError), not the project's code.
GENERATED = ("companion._generated", "companion.dialect.")


def _modules() -> list[ModuleType]:
    mods: list[ModuleType] = []
    for pkg_name in PACKAGES:
        pkg = importlib.import_module(pkg_name)
        mods.append(pkg)
        for info in pkgutil.walk_packages(pkg.__path__, prefix=f"{pkg_name}."):
            if info.name.endswith(".__main__") or info.name.startswith(GENERATED):
                continue  # a __main__ runs its program on import; generated code is not ours
            mods.append(importlib.import_module(info.name))
    return mods


MODULES = _modules()


def _exceptions() -> list[type[BaseException]]:
    """Every exception class defined (not merely imported) in a project module, nested ones included."""
    found: dict[str, type[BaseException]] = {}
    for mod in MODULES:
        todo = [c for _, c in inspect.getmembers(mod, inspect.isclass)
                if c.__module__ == mod.__name__ and "." not in c.__qualname__]
        while todo:
            cls = todo.pop()
            if issubclass(cls, BaseException):
                found[f"{cls.__module__}.{cls.__qualname__}"] = cls
            todo += [c for name, c in vars(cls).items()
                     if inspect.isclass(c) and c.__qualname__ == f"{cls.__qualname__}.{name}"]
    return [found[k] for k in sorted(found)]


EXCEPTIONS = _exceptions()


def test_the_walk_finds_the_packages_and_their_exceptions() -> None:
    names = {m.__name__ for m in MODULES}
    assert {"swarm_sitl.runner", "companion.wire", "sim_bridge.fdm", "fmu_gateway.errors"} <= names
    assert len(EXCEPTIONS) >= 20  # the walk saw them, so an empty walk cannot pass


@pytest.mark.parametrize("exc", EXCEPTIONS, ids=lambda e: f"{e.__module__}.{e.__qualname__}")
def test_every_project_exception_derives_from_swarm_error(exc: type[BaseException]) -> None:
    assert issubclass(exc, SwarmError), f"{exc.__module__}.{exc.__qualname__} bases {exc.__bases__}"


@pytest.mark.parametrize("name", ["swarm_sitl.campaign.CampaignError", "swarm_sitl.runfolder.RunFolderError",
                                  "swarm_sitl.runner.RunAborted", "swarm_sitl.faultmodel.FaultModelError",
                                  "swarm_sitl.scenario.ScenarioError", "sim_bridge.process.UsageError"])
def test_what_the_cli_prints_as_one_line_is_a_user_error(name: str) -> None:
    module, _, cls = name.rpartition(".")
    assert issubclass(getattr(importlib.import_module(module), cls), UserError)


@pytest.mark.parametrize(("name", "builtin"), [
    ("swarm_sitl.campaign.CampaignError", ValueError), ("swarm_sitl.runfolder.RunFolderError", OSError),
    ("swarm_sitl.faultmodel.FaultModelError", ValueError), ("companion.wire.WireError", ValueError),
    ("sim_bridge.fdm.FdmError", RuntimeError), ("swarm_sitl.runfolder.SummaryError", ValueError),
])
def test_the_builtin_base_callers_catch_is_kept(name: str, builtin: type[BaseException]) -> None:
    module, _, cls = name.rpartition(".")
    assert issubclass(getattr(importlib.import_module(module), cls), builtin)
