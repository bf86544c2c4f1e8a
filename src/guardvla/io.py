"""Atomic file writes and JSONL metrics: nothing already written is lost when a run is interrupted; ``readable``
turns whatever a broken or hostile input file raises into one line that names the file."""

from __future__ import annotations

import contextlib
import hashlib
import json
import os
import pickle
import tempfile
import zipfile
from pathlib import Path
from typing import Any, Callable, Iterator

from guardvla.errors import ConfigError, GuardVLAError


@contextlib.contextmanager
def readable(what: str) -> Iterator[None]:
    """Inside, any error that reading ``what`` (a file or folder, named in the message) can raise becomes one
    GuardVLAError line: truncated or random bytes, bad JSON, a list where a map belongs, wrong shapes, a missing
    field, a pickle where none is allowed. GuardVLA's own errors (and ConfigError) pass through unchanged."""
    try:
        from safetensors import SafetensorError
    except ImportError:  # pragma: no cover - safetensors is a dependency
        SafetensorError = OSError
    try:
        yield
    except (GuardVLAError, ConfigError):
        raise
    except (OSError, ValueError, KeyError, TypeError, IndexError, AttributeError, RuntimeError, EOFError,
            UnicodeDecodeError, zipfile.BadZipFile, pickle.UnpicklingError, SafetensorError) as e:
        first = (str(e).strip().splitlines() or [""])[0][:160]
        raise GuardVLAError(f"{what} cannot be read: {type(e).__name__}{': ' + first if first else ''}") from None


def _atomic(path: Path, write: Callable[[str], None], suffix: str = "") -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    # The temporary name starts with a dot (never matched by dataset globs) and ends with ``suffix`` so that
    # writers which append their own extension (numpy's savez) write exactly this path.
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.tmp.", suffix=suffix)
    os.close(fd)
    try:
        write(tmp)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        if os.path.exists(tmp):
            os.unlink(tmp)
        raise


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` via a temporary file and a rename."""
    _atomic(Path(path), lambda tmp: Path(tmp).write_text(text))


def atomic_write_json(path: Path, obj: Any) -> None:
    atomic_write_text(Path(path), json.dumps(obj, indent=2, sort_keys=False) + "\n")


def atomic_save(path: Path, save_fn: Callable[[str], None], suffix: str = "") -> None:
    """Call ``save_fn(tmp_path)`` and rename the result onto ``path`` (suffix keeps e.g. ``.npz`` tools happy)."""
    _atomic(Path(path), save_fn, suffix)


class JsonlLogger:
    """Append one JSON object per line; flushed after every record so a crash keeps what was logged."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._fh = self.path.open("a")

    def log(self, **record: Any) -> None:
        self._fh.write(json.dumps(record) + "\n")
        self._fh.flush()

    def close(self) -> None:
        self._fh.close()

    def __enter__(self) -> "JsonlLogger":
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


def weights_identity(folder: Path) -> list:
    """Each weight file of a checkpoint folder by content (sha256) when under 256 MiB, else by name, size and
    modification time (checkpoints are written atomically, so a rewritten model changes them): what tells a
    retrained model from the one a cache was made from, cheap at any size."""
    out = []
    for f in sorted(Path(folder).resolve().glob("*.safetensors")):
        st = f.stat()
        out.append(sha256_file(f) if st.st_size < (1 << 28) else [f.name, st.st_size, st.st_mtime_ns])
    return out


def sha256_file(path: Path) -> str:
    """Hex sha256 of a file, read in 1 MiB blocks (checkpoints can be large)."""
    h = hashlib.sha256()
    with Path(path).open("rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
