"""The API service: POST a scene, get a damage-minimising removal sequence (FastAPI)."""
