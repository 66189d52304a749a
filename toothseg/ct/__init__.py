"""CT / CBCT volumes: one closed mesh per tooth, crown and root, numbered in FDI (paper 002).

``reconstruct(path_or_volume)`` is the library call behind ``toothseg ct``; readers are in
:mod:`toothseg.io.volume`, the phantom generator in :mod:`toothseg.ct.phantom`.
"""

from toothseg.ct.pipeline import CTResult, CTSettings, CTTooth, reconstruct
from toothseg.io.volume import Volume, load_volume

__all__ = ["CTResult", "CTSettings", "CTTooth", "Volume", "load_volume", "reconstruct"]
