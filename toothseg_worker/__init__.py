"""ToothSeg workers: the job runner shared by both modes, the embedded process pool and the
Celery app (``celery -A worker worker`` loads :mod:`worker.celery`).

Importing this package does not import Celery.
"""
