"""Training of the tooth U-Net (optional extra: ``pip install toothseg[train]``).

Modules
-------
dataset
    Folder validation and per-scan cache of geometry images, targets and weights,
    built through :func:`toothseg.auto.pipeline.prepare_scan` (the inference path).
augment
    Paper 000 §3.2 augmentation plus contrast / resolution / hole / island jitter.
unet
    The U-Net and the export wrapper.
loss
    Boundary-weighted cross entropy (paper 000 Eq. 7) plus the core head's loss.
train
    Training loop with progress bar and resumable checkpoint; ``main(argv)``.
export
    ONNX export with metadata and onnxruntime verification.
cv
    Cross-validation split by patient.

Only this package imports torch; :mod:`toothseg` itself never does.
"""
