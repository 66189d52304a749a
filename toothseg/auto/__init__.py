"""The automatic segmentation of one scan: trim, harmonic map, geometry image, U-Net,
back-projection, max-flow refinement, FDI numbering (``toothseg.segment`` is its entry).
"""
