"""The HTTP service (FastAPI): ``warpgrasp serve``."""
