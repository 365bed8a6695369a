"""The package's version, from its installed metadata (pyproject.toml's, the one place it is
written)."""

from __future__ import annotations

from importlib.metadata import PackageNotFoundError, version


def package_version() -> str:
    """dempc-market's version; "unknown" when running from a source tree not installed."""
    try:
        return version("dempc-market")
    except PackageNotFoundError:
        return "unknown"
