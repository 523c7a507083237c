"""The sequence loaders by layout: how to recognise a directory of each layout and how to open it.

Each loader module registers its :class:`Loader` when it is imported, so that
:func:`nr_reloc.datasets.open_sequence` and :func:`nr_reloc.datasets.detect_layout` consult this table
instead of importing loaders by name. The file-based loaders of this package (7-Scenes, RIO-10,
TUM RGB-D) register from ``nr_reloc.datasets`` itself; loaders that live above it register from
their own package (``import nr_reloc.bags`` registers the rosbag2 loader), so that datasets never
imports them.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable

from nr_reloc.frame import DatasetError


@dataclass(frozen=True)
class Loader:
    """One sequence layout.

    Attributes:
        layout: its name (``"7scenes"``, ``"rio10"``, ``"tum"``, ``"bag"``), what ``detect_layout`` returns.
        detect: ``detect(path) -> bool`` for an existing directory: whether it has this layout. It
            looks at file names only (it runs for every sequence opened) and raises nothing.
        open: ``open(path, **options) -> FrameSequence`` over the whole directory; it raises
            ``DatasetError`` naming what is wrong with a directory that is not of its layout.
        options: the keywords ``open`` takes besides the path, passed through by ``open_sequence``.
        noun: sequences of the layout in the plural, for messages (``"bags"``).
        recorded_timestamps: the frames carry recorded timestamps; False where the loader
            synthesizes them at a nominal rate (a bag conversion then stamps them at its own rate).
        order: detection order, lowest first: a layout whose marker files another layout's
            directories may also hold (RIO-10 sequences hold 7-Scenes style frames) goes first.
    """

    layout: str
    detect: Callable[[Path], bool]
    open: Callable[..., Any]
    options: frozenset[str] = frozenset()
    noun: str = ""
    recorded_timestamps: bool = False
    order: int = 100


_LOADERS: dict[str, Loader] = {}

#: Layouts registered from packages above this one: the file that marks such a directory, the layout
#: and the module whose import registers its loader (the hint given when it is not registered).
REGISTERED_ELSEWHERE = (("metadata.yaml", "bag", "nr_reloc.bags"),)


def register(loader: Loader) -> Loader:
    """Add ``loader`` (replacing one registered before for the same layout) and return it."""
    _LOADERS[loader.layout] = loader
    return loader


def registered() -> tuple[Loader, ...]:
    """The registered loaders in detection order."""
    return tuple(sorted(_LOADERS.values(), key=lambda ld: (ld.order, ld.layout)))


def loader_for(layout: str) -> Loader:
    """The registered loader of ``layout``; DatasetError (naming the module to import, where one is known) otherwise."""
    try:
        return _LOADERS[layout]
    except KeyError:
        pass
    for _, name, module in REGISTERED_ELSEWHERE:
        if name == layout:
            raise DatasetError(f"no loader for {layout} sequences is registered: import {module} first")
    raise DatasetError(f"no loader for {layout!r} sequences is registered (registered: {', '.join(sorted(_LOADERS))})")
