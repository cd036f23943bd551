"""A primitive library: named primitives plus what was learned about them, saved as versioned files.

Layout on disk::

    DIR/versions/0001/library.json   one immutable version per save
    DIR/versions/0002/library.json
    DIR/CURRENT                      the version number that loads by default

A save writes a new version into a temporary folder, fsyncs it and renames it into place, then
rewrites ``CURRENT`` atomically: a process killed at any instant leaves every earlier version whole.

``library.json`` holds ``format``, ``version``, ``created`` (UTC ISO time), ``primitives``
(name -> {"kind", "config"}), ``sections`` (free-form JSON other layers keep beside the primitives,
such as coarse models) and ``provenance`` (how the primitives were made).
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import os
import tempfile
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from daisyd.primitives import (
    MirroredPrimitive,
    NeuralPrimitive,
    Primitive,
    SinusoidPrimitive,
    StandStill,
)

FORMAT = 1

#: The libraries shipped inside the package: sinusoid primitives trained by ``daisyd train``, and the
#: neural ones where present.
SHIPPED_LIBRARY = Path(__file__).resolve().parent / "default_library"
SHIPPED_NN_LIBRARY = Path(__file__).resolve().parent / "default_library_nn"

#: The paper's library, in the order the planner enumerates it.
FORWARD, TURN_RIGHT, TURN_LEFT, STAND = "forward", "turn_right", "turn_left", "stand"
PAPER_PRIMITIVES = (FORWARD, TURN_RIGHT, TURN_LEFT, STAND)


class LibraryError(ValueError):
    """A library on disk is missing, malformed, or of an unknown format."""


def fingerprint(primitive: Primitive) -> str:
    """A sha256 (64 hex digits) of what ``primitive`` does: its kind and its canonical JSON config.

    A mirror's is taken over its source's fingerprint, not its source's name, so that turn left
    changes with the turn right it mirrors. Stand still has no parameters: its fingerprint is fixed.
    A primitive saved and loaded again keeps its fingerprint (configs hold floats that round-trip).
    """
    if isinstance(primitive, MirroredPrimitive):
        config: Any = {"source": fingerprint(primitive.source)}
    else:
        config = primitive.to_config()
    text = json.dumps({"kind": primitive.kind, "config": config}, sort_keys=True, separators=(",", ":"),
                      allow_nan=False)
    return hashlib.sha256(text.encode()).hexdigest()


def fsync_dir(path: Path) -> None:
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
    finally:
        os.close(fd)


def atomic_write_text(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` so that readers see either the old or the new file, never a torn one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    fsync_dir(path.parent)


@dataclass
class PrimitiveLibrary:
    """Named primitives, in planning order, with the sections and provenance saved beside them."""

    primitives: dict[str, Primitive] = field(default_factory=dict)
    sections: dict[str, Any] = field(default_factory=dict)
    provenance: dict[str, Any] = field(default_factory=dict)
    version: int | None = None

    def __getitem__(self, name: str) -> Primitive:
        try:
            return self.primitives[name]
        except KeyError:
            raise KeyError(f"unknown primitive {name!r}; library has {sorted(self.primitives)}") from None

    def __contains__(self, name: object) -> bool:
        return name in self.primitives

    def __iter__(self) -> Iterator[str]:
        return iter(self.primitives)

    @property
    def names(self) -> list[str]:
        return list(self.primitives)

    def fingerprints(self) -> dict[str, str]:
        """Name -> :func:`fingerprint` of every primitive, in planning order."""
        return {name: fingerprint(p) for name, p in self.primitives.items()}

    def with_mirror(self, name: str, source: str) -> PrimitiveLibrary:
        """Add ``name`` as the mirror of ``source`` (turn left from turn right)."""
        self.primitives[name] = MirroredPrimitive(self[source], source)
        return self

    # -- serialisation -----------------------------------------------------------------------------
    def to_json(self) -> dict[str, Any]:
        prims = {name: {"kind": p.kind, "config": p.to_config()} for name, p in self.primitives.items()}
        return {"format": FORMAT, "primitives": prims, "sections": self.sections, "provenance": self.provenance}

    @classmethod
    def from_json(cls, data: Mapping[str, Any]) -> PrimitiveLibrary:
        if data.get("format") != FORMAT:
            raise LibraryError(f"unknown library format {data.get('format')!r} (this daisyd reads {FORMAT})")
        lib = cls(sections=dict(data.get("sections", {})), provenance=dict(data.get("provenance", {})),
                  version=data.get("version"))
        mirrors: list[tuple[str, str]] = []
        for name, entry in data["primitives"].items():
            kind, cfg = entry["kind"], entry.get("config", {})
            if kind == SinusoidPrimitive.kind:
                lib.primitives[name] = SinusoidPrimitive.from_config(cfg)
            elif kind == NeuralPrimitive.kind:
                lib.primitives[name] = NeuralPrimitive.from_config(cfg)
            elif kind == StandStill.kind:
                lib.primitives[name] = StandStill()
            elif kind == MirroredPrimitive.kind:
                mirrors.append((name, cfg["source"]))
                lib.primitives[name] = StandStill()  # placeholder keeps the saved order; replaced below
            else:
                raise LibraryError(f"primitive {name!r} has unknown kind {kind!r}")
        for name, source in mirrors:
            if source not in lib.primitives or isinstance(lib.primitives[source], MirroredPrimitive):
                raise LibraryError(f"mirror {name!r} refers to missing primitive {source!r}")
            lib.primitives[name] = MirroredPrimitive(lib.primitives[source], source)
        return lib

    # -- versioned storage -------------------------------------------------------------------------
    def save(self, directory: str | os.PathLike[str]) -> int:
        """Write this library as a new version under ``directory`` and make it current. Returns the version."""
        root = Path(directory)
        versions = root / "versions"
        versions.mkdir(parents=True, exist_ok=True)
        version = max(list_versions(root), default=0) + 1
        data = self.to_json()
        data["version"] = version
        data["created"] = _dt.datetime.now(_dt.UTC).isoformat(timespec="seconds")
        tmp = Path(tempfile.mkdtemp(dir=versions, prefix=".incoming-"))
        atomic_write_text(tmp / "library.json", json.dumps(data, indent=1))
        os.replace(tmp, versions / f"{version:04d}")
        fsync_dir(versions)
        atomic_write_text(root / "CURRENT", f"{version}\n")
        self.version = version
        return version

    @classmethod
    def load(cls, directory: str | os.PathLike[str], version: int | None = None) -> PrimitiveLibrary:
        """Load ``version`` (default: the current one) from ``directory``."""
        root = Path(directory)
        if version is None:
            version = current_version(root)
        path = root / "versions" / f"{version:04d}" / "library.json"
        try:
            data = json.loads(path.read_text())
        except FileNotFoundError:
            raise LibraryError(f"no library version {version} in {root}") from None
        except json.JSONDecodeError as e:
            raise LibraryError(f"{path} is not valid JSON: {e}") from None
        return cls.from_json(data)


def list_versions(directory: str | os.PathLike[str]) -> list[int]:
    """Saved version numbers under ``directory``, ascending."""
    versions = Path(directory) / "versions"
    if not versions.is_dir():
        return []
    return sorted(int(p.name) for p in versions.iterdir() if p.name.isdigit() and (p / "library.json").exists())


def current_version(directory: str | os.PathLike[str]) -> int:
    root = Path(directory)
    try:
        return int((root / "CURRENT").read_text().strip())
    except FileNotFoundError:
        found = list_versions(root)
        if not found:
            raise LibraryError(f"{root} holds no primitive library") from None
        return found[-1]
    except ValueError:
        raise LibraryError(f"{root / 'CURRENT'} does not hold a version number") from None
