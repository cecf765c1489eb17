"""The service reads the package-wide settings (``warpgrasp.settings``)."""

from ..settings import Settings, SettingsError

__all__ = ["Settings", "SettingsError"]
