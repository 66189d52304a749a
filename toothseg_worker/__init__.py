"""ToothSeg workers: the job runner shared by both modes, the embedded process pool and the
Celery app (``celery -A toothseg_worker worker`` loads :mod:`toothseg_worker.celery`).

Importing this package does not import Celery.
"""
