"""Name lookups shared by every registry: plugin folders found on disk, and did-you-mean errors."""

from __future__ import annotations

import difflib
import pkgutil
from pathlib import Path
from typing import Iterable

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
