"""The one dynamic import of the project: a user's own module, named in an experiment or genome
file as ``module:Name`` (a controller, a fitness function), imported so that it registers
itself. ``tests/test_layers.py`` allows ``importlib.import_module`` here only."""

from __future__ import annotations

import importlib
import importlib.util


class PluginError(ValueError):
    """A part named ``module:Name`` that cannot be found: one line for the user, no traceback."""

    user_facing = True


def module_exists(module: str) -> bool:
    """Whether ``module`` can be found on sys.path, checked package by package (``find_spec`` of
    ``a.b`` imports ``a`` and raises if ``a`` is missing)."""
    parts = module.split(".")
    if not all(p.isidentifier() for p in parts):
        return False
    return all(importlib.util.find_spec(".".join(parts[:i])) is not None for i in range(1, len(parts) + 1))


def import_user_module(name: str, what: str) -> None:
    """Import the module of ``name`` (``module:Name``) so that it registers ``Name``; ``what``
    names the thing in the error ("controller 'x:Y'"). An error raised while importing a module
    that exists is the module's own and propagates as it is."""
    module = name.split(":", 1)[0]
    if not module_exists(module):
        raise PluginError(f"{what}: there is no module {module} to import")
    importlib.import_module(module)
