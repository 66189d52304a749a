"""The server core shared by the API (``toothseg_service``) and the workers
(``toothseg_worker``): settings, job store, result storage, the job view, problem documents.

It imports neither of them, nor FastAPI.
"""
