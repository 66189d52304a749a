"""ToothSeg: automatic tooth segmentation of intraoral scans.

>>> import toothseg
>>> seg = toothseg.segment("examples/lower_jaw.ply")     # doctest: +SKIP
>>> seg.labels.shape, seg.jaw                             # doctest: +SKIP
"""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version
from typing import TYPE_CHECKING, Any

try:
    __version__ = version("toothseg")  # written once, in pyproject.toml
except PackageNotFoundError:  # a source tree on sys.path that was never installed
    __version__ = "0+unknown"

if TYPE_CHECKING:
    from toothseg.segmentation import Segmentation


def segment(*args: Any, **kwargs: Any) -> Segmentation:
    """Segment one scan; see :func:`toothseg.auto.pipeline.segment`."""
    from toothseg.auto.pipeline import segment as _segment

    return _segment(*args, **kwargs)


def load_mesh(*args: Any, **kwargs: Any) -> Any:
    """Load a mesh file; see :func:`toothseg.io.mesh_io.load_mesh`."""
    from toothseg.io.mesh_io import load_mesh as _load

    return _load(*args, **kwargs)


__all__ = ["__version__", "load_mesh", "segment"]
