"""Learned and geometric building blocks. Nothing here imports pipelines, service or clients."""
