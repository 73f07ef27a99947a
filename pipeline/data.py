"""Reading a baked dataset for learning: ``sdfbake.data`` (docs/DATASETS.md).

:class:`SampleDataset` reads ``OUT/dataset.csv`` (:mod:`sdfbake.pipeline.dataset`) and the
``samples.npz`` of each mesh, memory-mapped: opening a dataset of thousands of meshes reads
only their headers, and a batch touches only the pages of the samples it draws. numpy only;
:func:`torch_dataset` wraps it as a PyTorch ``Dataset`` when torch is installed.

Example
-------
>>> from sdfbake import data
>>> ds = data.SampleDataset("out", split="train")
>>> b = ds.batch(4096, rng=np.random.default_rng(0))
>>> b.points.shape, b.distances.shape, b.mesh.shape
((4096, 3), (4096,), (4096,))
"""

from __future__ import annotations

import csv
import struct
import zipfile
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import numpy.lib.format as npy_format

# the per-sample arrays of samples.npz, memory-mapped; the others are small and read whole
SAMPLE_ARRAYS = ("points", "distances", "gradients", "kind")


class DatasetError(ValueError):
    """A dataset file that cannot be read: the message names the file and the problem."""


def open_npz(path: str | Path, mmap: tuple[str, ...] = SAMPLE_ARRAYS) -> dict[str, np.ndarray]:
    """The arrays of an uncompressed ``.npz`` (``numpy.savez``): those named in ``mmap`` as
    read-only memory maps, the others read into memory.

    ``numpy.load`` cannot memory-map an archive's members; an uncompressed member is an
    ``.npy`` file stored as it is, so its data starts at a known offset of the archive.
    """
    path = Path(path)
    out: dict[str, np.ndarray] = {}
    try:
        with zipfile.ZipFile(path) as z, open(path, "rb") as f:
            for info in z.infolist():
                key = info.filename.removesuffix(".npy")
                if key not in mmap:
                    out[key] = np.load(z.open(info), allow_pickle=False)
                    continue
                if info.compress_type != zipfile.ZIP_STORED:
                    raise DatasetError(f"{path}: {info.filename} is compressed; write samples "
                                       "with numpy.savez (not savez_compressed) to memory-map them")
                f.seek(info.header_offset)
                local = f.read(30)
                if local[:4] != b"PK\x03\x04":
                    raise DatasetError(f"{path}: {info.filename}: bad local zip header")
                name_len, extra_len = struct.unpack("<HH", local[26:30])
                f.seek(info.header_offset + 30 + name_len + extra_len)
                version = npy_format.read_magic(f)
                read_header = (npy_format.read_array_header_1_0 if version == (1, 0)
                               else npy_format.read_array_header_2_0)
                shape, fortran, dtype = read_header(f)
                if dtype.hasobject:
                    raise DatasetError(f"{path}: {info.filename} holds Python objects")
                if int(np.prod(shape)) == 0:
                    out[key] = np.empty(shape, dtype)
                else:
                    out[key] = np.memmap(path, dtype=dtype, mode="r", offset=f.tell(),
                                         shape=shape, order="F" if fortran else "C")
    except (OSError, zipfile.BadZipFile, ValueError) as exc:
        if isinstance(exc, DatasetError):
            raise
        raise DatasetError(f"{path}: not a readable samples file: {exc}") from None
    return out


@dataclass(frozen=True)
class MeshSamples:
    """The samples of one mesh (``samples.npz``), normalized frame; see
    :class:`sdfbake.pipeline.samples.SampleSet` for each array's meaning.

    ``points`` (n, 3) float32, ``distances`` (n,) float32, ``gradients`` (n, 3) float32 or
    None, ``kind`` (n,) int8 (sigma index, −1 uniform) are memory-mapped.
    """

    name: str
    split: str
    points: np.ndarray
    distances: np.ndarray
    gradients: np.ndarray | None
    kind: np.ndarray
    sigmas: np.ndarray
    normalized_from_world: np.ndarray
    world_from_normalized: np.ndarray
    normalization: str

    def __len__(self) -> int:
        return len(self.distances)

    def to_world(self, points: np.ndarray, distances: np.ndarray | None = None
                 ) -> tuple[np.ndarray, np.ndarray | None]:
        """Normalized points (n, 3) (and distances (n,)) → world units (float64)."""
        m = self.world_from_normalized
        p = np.asarray(points, np.float64) @ m[:3, :3].T + m[:3, 3]
        d = None if distances is None else np.asarray(distances, np.float64) * m[0, 0]
        return p, d


@dataclass(frozen=True)
class Batch:
    """Samples drawn across meshes: ``mesh`` (B,) int64 indices into the dataset, ``points``
    (B, 3) float32, ``distances`` (B,) float32, ``gradients`` (B, 3) float32 or None."""

    mesh: np.ndarray
    points: np.ndarray
    distances: np.ndarray
    gradients: np.ndarray | None


class SampleDataset:
    """The meshes of ``root/dataset.csv`` that have samples, memory-mapped.

    Parameters
    ----------
    root : path
        A results folder (with ``dataset.csv``) or the ``dataset.csv`` itself.
    split : str, optional
        Keep only ``train``, ``val`` or ``test`` meshes.
    validated : bool
        Keep only meshes whose grid passed validation (``validation`` is ``pass``).
    """

    def __init__(self, root: str | Path, split: str | None = None, validated: bool = False):
        index = Path(root)
        if index.is_dir():
            index = index / "dataset.csv"
        if not index.is_file():
            raise DatasetError(f"{index}: no dataset index (sdfbake bake writes OUT/dataset.csv)")
        if split not in (None, "train", "val", "test"):
            raise DatasetError(f"split {split!r}: not train, val or test")
        with open(index, newline="", encoding="utf-8") as f:
            rows = list(csv.DictReader(f))
        if rows and "samples" not in rows[0]:
            raise DatasetError(f"{index}: no samples column; not a dataset.csv of sdfbake")
        self.root = index.parent
        self.rows = [r for r in rows if r["samples"] and (split is None or r["split"] == split)
                     and (not validated or r["validation"] == "pass")]
        self.names = [r["name"] for r in self.rows]
        self._meshes: list[MeshSamples | None] = [None] * len(self.rows)
        self._offsets: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.rows)

    def __getitem__(self, i: int) -> MeshSamples:
        if not -len(self) <= i < len(self):
            raise IndexError(f"mesh {i} of a dataset of {len(self)}")
        i %= len(self)
        if self._meshes[i] is None:
            row = self.rows[i]
            z = open_npz(self.root / row["samples"])
            self._meshes[i] = MeshSamples(
                name=row["name"], split=row["split"], points=z["points"],
                distances=z["distances"], gradients=z.get("gradients"), kind=z["kind"],
                sigmas=z["sigmas"], normalized_from_world=z["normalized_from_world"],
                world_from_normalized=z["world_from_normalized"],
                normalization=str(z["normalization"]),
            )
        return self._meshes[i]

    def __iter__(self) -> Iterator[MeshSamples]:
        return (self[i] for i in range(len(self)))

    @property
    def offsets(self) -> np.ndarray:
        """(meshes + 1,) int64: mesh ``i``'s samples are global indices ``offsets[i]`` …
        ``offsets[i + 1] − 1`` (opens every mesh's header once)."""
        if self._offsets is None:
            self._offsets = np.concatenate([[0], np.cumsum([len(m) for m in self])]).astype(np.int64)
        return self._offsets

    def batch(self, size: int, rng: np.random.Generator, meshes: int | None = None) -> Batch:
        """``size`` samples drawn with replacement.

        With ``meshes`` None, uniformly over all samples of all meshes; else from ``meshes``
        meshes drawn uniformly, ``size // meshes`` samples each (DeepSDF's batches; ``size``
        must be a multiple of ``meshes``). Reads only the drawn rows of each memory map.
        """
        if len(self) == 0:
            raise DatasetError(f"{self.root}: the dataset has no meshes with samples")
        if meshes is None:
            picks = rng.integers(0, self.offsets[-1], size)
            mesh = np.searchsorted(self.offsets, picks, side="right") - 1
            local = picks - self.offsets[mesh]
        else:
            if meshes <= 0 or size % meshes:
                raise ValueError(f"size {size} is not a multiple of meshes {meshes}")
            chosen = rng.integers(0, len(self), meshes)
            counts = np.array([len(self[int(m)]) for m in chosen])
            mesh = np.repeat(chosen, size // meshes)
            local = (rng.random(size) * np.repeat(counts, size // meshes)).astype(np.int64)
        points = np.empty((size, 3), np.float32)
        distances = np.empty(size, np.float32)
        has_grad = all(self[int(m)].gradients is not None for m in np.unique(mesh))
        gradients = np.empty((size, 3), np.float32) if has_grad else None
        for m in np.unique(mesh):
            at = np.flatnonzero(mesh == m)
            rows = local[at]
            order = np.argsort(rows, kind="stable")  # ascending reads of the map
            s = self[int(m)]
            points[at[order]] = s.points[rows[order]]
            distances[at[order]] = s.distances[rows[order]]
            if gradients is not None:
                gradients[at[order]] = s.gradients[rows[order]]
        return Batch(mesh=mesh.astype(np.int64), points=points, distances=distances,
                     gradients=gradients)


def torch_dataset(data: SampleDataset, samples_per_mesh: int) -> Any:
    """A PyTorch ``Dataset`` of ``data``: item ``i`` is ``samples_per_mesh`` samples of mesh
    ``i`` drawn with replacement by torch's generator (so ``torch.manual_seed`` and the
    ``DataLoader``'s worker seeds make it reproducible), as a dict of tensors ``mesh`` (),
    ``points`` (k, 3), ``sdf`` (k,) and, when stored, ``gradients`` (k, 3).

    Needs torch; :class:`SampleDataset` does not.
    """
    try:
        import torch
    except ImportError:
        raise ImportError("sdfbake.data.torch_dataset needs PyTorch (pip install torch); "
                          "SampleDataset works without it") from None

    class TorchSamples(torch.utils.data.Dataset):
        def __len__(self) -> int:
            return len(data)

        def __getitem__(self, i: int) -> dict[str, Any]:
            s = data[i]
            rows = torch.randint(len(s), (samples_per_mesh,)).sort().values.numpy()
            item = {"mesh": torch.tensor(i), "points": torch.from_numpy(s.points[rows]),
                    "sdf": torch.from_numpy(s.distances[rows])}
            if s.gradients is not None:
                item["gradients"] = torch.from_numpy(s.gradients[rows])
            return item

    return TorchSamples()
