"""The shapes a prior config names, by role: training, validation (held-out meshes), test."""
from __future__ import annotations

from dataclasses import dataclass, field

from ..config import SourceConfig, mesh_folder
from .meshes import MeshError, augmented, list_meshes, load_shape
from .procedural import make


@dataclass
class Split:
    """Shapes by role: ``train`` (code order), ``validation`` (held-out meshes), ``test``
    (held-out procedural)."""

    train: list
    validation: list
    test: list
    repeats: list[int] = field(default_factory=list)  # per training shape: draws per epoch


def missing_folders(src: SourceConfig) -> list[str]:
    """The configured mesh folders that are not on this machine."""
    return [m.folder for m in src.meshes if not mesh_folder(m.folder).is_dir()]


def resolve_sources(src: SourceConfig, with_meshes: bool = True) -> Split:
    """The shapes of ``src``; a mesh folder that is missing or lacks a named validation mesh is
    a MeshError (one line, naming it)."""
    # Settings first, before any mesh is read (a bad factor would fail inside the copy).
    if any(len(st) != 3 or min(st) <= 0 for m in src.meshes for st in m.stretch):
        raise MeshError("prior.source.meshes[].stretch entries must be three positive factors [sx, sy, sz]")
    train, val, test, repeats = [], [], [], []
    if src.procedural:
        train += [make(src.category, s) for s in range(*src.train_seeds)]
        repeats += [1] * len(train)
        test += [make(src.category, s) for s in range(*src.test_seeds)]
    if with_meshes:
        for m in src.meshes:
            folder = mesh_folder(m.folder)
            if not folder.is_dir():
                raise MeshError(f"mesh folder not found: {folder} (train without it: "
                                f"'prior.source.meshes=[]', or point prior.source.meshes[].folder at yours)")
            held = set(m.validation)
            paths = list_meshes(folder)
            missing = held - {p.stem for p in paths}
            if missing:
                raise MeshError(f"validation meshes not in {folder}: {sorted(missing)}")
            for p in paths:
                shape = load_shape(p, src.category, m.rotate_y_deg, m.long_axis_x)
                if p.stem in held:
                    val.append(shape)
                    continue
                copies = [shape]
                if m.mirror:
                    copies.append(augmented(shape, mirror=True))
                copies += [augmented(shape, stretch=tuple(st)) for st in m.stretch]
                train += copies
                repeats += [m.repeat] * len(copies)
    if not train:
        raise MeshError("no training shapes: enable prior.source.procedural or add prior.source.meshes")
    if any(r < 1 for r in repeats):
        raise MeshError("prior.source.meshes[].repeat must be >= 1")
    return Split(train, val, test, repeats)
