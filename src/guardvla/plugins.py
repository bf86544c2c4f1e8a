"""The plugin registry that carriers, model families, attacks and baselines share (plugin folders found on
disk), and the did-you-mean errors of every name lookup."""

from __future__ import annotations

import difflib
import importlib
import pkgutil
from pathlib import Path
from typing import Callable, Iterable

from guardvla.config import ConfigError


def unknown_name(what: str, name: str, known: Iterable[str]) -> ConfigError:
    """The one-line error for an unknown name, with the closest known one suggested."""
    known = list(known)
    close = difflib.get_close_matches(name, known, n=1)
    hint = f"; did you mean {close[0]!r}?" if close else ""
    return ConfigError(f"unknown {what} {name!r}{hint} (known: {', '.join(known)})")


def check_name(what: str, name: str, known: Iterable[str]) -> None:
    known = list(known)
    if name not in known:
        raise unknown_name(what, name, known)


def plugin_folders(package_file: str, module: str) -> list[str]:
    """Names (``_`` -> ``-``) of the sub-packages next to ``package_file`` that contain ``<module>.py``."""
    here = Path(package_file).parent
    return sorted(m.name.replace("_", "-") for m in pkgutil.iter_modules([str(here)])
                  if m.ispkg and (here / m.name / f"{module}.py").is_file())


class PluginRegistry:
    """Plugins found on disk: one sub-package per plugin under ``package`` (``<name with _>/<module>.py``), whose
    module registers its class (with whatever goes with it, e.g. its config class) under ``@register(name,
    ...)`` when it is imported. Nothing is imported before a name is asked for, so a plugin's own dependencies
    (an optional extra) cost nothing until it is used. ``attribute``: the class attribute the name is set on."""

    def __init__(self, what: str, package_file: str, package: str, module: str, attribute: str = "name"):
        self.what, self.package_file, self.package, self.module = what, package_file, package, module
        self.attribute = attribute
        self.entries: dict[str, tuple] = {}

    def register(self, name: str, *extra) -> Callable[[type], type]:
        def deco(cls: type) -> type:
            setattr(cls, self.attribute, name)
            self.entries[name] = (cls, *extra)
            return cls

        return deco

    def names(self) -> list[str]:
        return plugin_folders(self.package_file, self.module)

    def load(self, name: str) -> tuple:
        """(the class, *what was registered with it) of plugin ``name``; a one-line error with a did-you-mean
        for an unknown one."""
        check_name(self.what, name, self.names())
        importlib.import_module(f"{self.package}.{name.replace('-', '_')}.{self.module}")
        return self.entries[name]
