"""api: the job service (FastAPI), its dashboard and the `factory` command line (docs/job_service.md)."""
