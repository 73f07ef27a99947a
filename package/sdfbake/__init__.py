"""sdfbake: bake triangle meshes into sparse, quantized signed-distance grids."""


def _source_version() -> str:
    """The version in the source checkout's pyproject.toml (a development overlay has no
    installed metadata)."""
    import re
    from pathlib import Path

    try:
        text = (Path(__file__).resolve().parents[2] / "pyproject.toml").read_text()
    except OSError:
        return "0.0.0"
    found = re.search(r'^version = "([^"]+)"', text, re.MULTILINE)
    return found.group(1) if found else "0.0.0"


def __getattr__(name: str) -> str:
    """``__version__`` on first use: reading package metadata costs ~0.15 s, and every stage
    process imports this package."""
    if name != "__version__":
        raise AttributeError(f"module 'sdfbake' has no attribute {name!r}")
    from importlib.metadata import PackageNotFoundError, version

    try:
        value = version("sdfbake")
    except PackageNotFoundError:  # running from a source tree without an install
        value = _source_version()
    globals()["__version__"] = value
    return value


def load_grid(path, verify=True):
    """Open a baked grid file (``.safetensors`` or OpenVDB ``.vdb``); see :mod:`sdfbake.pipeline.grid`.

    ``verify`` checks the data checksum (``data_sha256``) before anything is read.
    """
    from sdfbake.pipeline.grid import load_grid as _load_grid

    return _load_grid(path, verify=verify)


__all__ = ["__version__", "load_grid"]
