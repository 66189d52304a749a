"""ToothSeg HTTP service: FastAPI app, job store, storage layout (see docs/SERVICE.md)."""
