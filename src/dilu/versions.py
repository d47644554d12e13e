"""The versions of dilu and its main dependencies, recorded with every run."""

from __future__ import annotations

from importlib import metadata

__all__ = ["package_versions"]

_PACKAGES = (
    "dilu",
    "highway-env",
    "gymnasium",
    "numpy",
    "faiss-cpu",
    "llama_cpp_python",
    "sentence-transformers",
    "torch",
    "httpx",
    "pydantic",
)


def package_versions() -> dict[str, str]:
    """Installed versions of dilu and the packages its results depend on."""
    versions = {}
    for name in _PACKAGES:
        try:
            versions[name] = metadata.version(name)
        except metadata.PackageNotFoundError:
            continue
    return versions
