"""Joining or starting the Ray cluster both commands run on, with settings that suit a small
machine as well as a cluster (measured on 2 cores: see the README's "Scaling out")."""

from __future__ import annotations

import os
from typing import Any

from ..models.detectors.base import MissingBackendError

RAY_HINT = (
    "--ray needs Ray: pip install 'warpgrasp[ray]' (ray[serve,data] 2.60, from PyPI; "
    "no weights or downloads at run time)"
)
# a local head's object store: frames are 1-4 MB and results smaller, so a fixed 512 MB is
# plenty; Ray's default (30% of memory) takes gigabytes from the replicas on a small machine
LOCAL_OBJECT_STORE_BYTES = 512 * 1024 * 1024


def import_ray() -> Any:
    """The ``ray`` module, or a MissingBackendError saying how to install it."""
    try:
        import ray
    except ImportError as exc:
        raise MissingBackendError(f"{RAY_HINT} ({exc})") from None
    return ray


def connect(address: str | None, num_cpus: int | None = None) -> Any:
    """Join the cluster at ``address`` (``auto``: the one ``ray start`` set up on this machine;
    ``ray://host:10001``: a remote one through Ray Client), or start a local one-machine
    cluster when ``address`` is None. Returns the ``ray`` module.

    A local cluster declares ``num_cpus`` (default: this machine's cores) and runs without a
    dashboard, with a 512 MB object store and with token authentication off unless the user
    set ``RAY_AUTH_MODE`` (it lives as long as this process and listens on 127.0.0.1 only)."""
    ray = import_ray()
    if ray.is_initialized():
        return ray
    if address is None:
        os.environ.setdefault("RAY_AUTH_MODE", "disabled")
        ray.init(
            num_cpus=num_cpus or os.cpu_count() or 1,
            include_dashboard=False,
            object_store_memory=LOCAL_OBJECT_STORE_BYTES,
            log_to_driver=False,
            configure_logging=False,
        )
    else:
        ray.init(address=address, log_to_driver=False)
    return ray
