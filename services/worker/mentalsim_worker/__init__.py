"""The worker service: Celery workers that each plan one scene variant's search tree."""
