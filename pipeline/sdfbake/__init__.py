"""sdfbake: bake triangle meshes into sparse, quantized signed-distance grids."""

from importlib.metadata import PackageNotFoundError, version

try:
    __version__ = version("sdfbake")
except PackageNotFoundError:  # running from a source tree without an install
    __version__ = "0.0.0"


def load_grid(path, verify=True):
    """Open a baked grid file (``.safetensors`` or OpenVDB ``.vdb``); see :mod:`sdfbake.pipeline.grid`.

    ``verify`` checks the data checksum (``data_sha256``) before anything is read.
    """
    from sdfbake.pipeline.grid import load_grid as _load_grid

    return _load_grid(path, verify=verify)


__all__ = ["__version__", "load_grid"]
