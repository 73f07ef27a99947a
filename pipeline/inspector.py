"""Look inside a baked grid with pyvista: ``sdfbake inspect RESULT_DIR_OR_GRID [--screenshot out.png]``.

The scene, all in **world** units:

- the zero isosurface: a contour of the dense field when ``N ≤ DENSE_MAX_N``, else marching
  cubes brick by brick over the stored bricks that change sign (the field is exact there);
- three orthogonal slices coloured by signed distance ('RdBu', symmetric range about 0: red
  inside, blue outside), movable with plane widgets in the window. Far regions show their
  conservative bound, not the distance (that is what the file stores);
- the outlines of the stored bricks, and on demand (``show_far``) of the far-field cells;
- the repaired mesh (``repaired.ply`` mapped by ``world_from_canonical``) and the original mesh
  as overlays;
- checkboxes (bottom left) toggling each layer, and a readout (top left) of the stored distance
  under the cursor.

In the window the slices are translucent (``SLICE_OPACITY``) so the whole isosurface shows
through them. ``--screenshot`` renders the same layers off-screen and writes a PNG: a cutaway
instead of the widgets. The octant facing the camera (``VIEW``: from +x +y +z, y up) is
removed from the isosurface at the centre of its bounds, and the slices are cut to that
octant's three inner faces, so the picture shows the surface, and on the cut faces the field
inside and around it; the rest of the slices would hide the surface and is left out.

Off-screen on a machine without a display, VTK is asked for its EGL window first
(:func:`prefer_headless_window`): its default order tries X (GLX) first and logs a warning
when there is no X server, before it falls back to EGL.
"""

from __future__ import annotations

import json
import logging
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from sdfbake.pipeline.grid import band_voxels

log = logging.getLogger("sdfbake.inspect")

DENSE_MAX_N = 256  # up to this resolution the isosurface and slices use the full dense field
SLICE_MAX_SAMPLES = 257  # larger grids are resampled to at most this many samples per axis
BRICK = 8
TILE = 8
WINDOW = (1280, 960)
COLORS = {"isosurface": "#e8c07d", "slices": "#2166ac", "repaired": "#4caf50", "original": "#9c27b0", "bricks": "#607d8b",
          "far": "#ff9800"}
SLICE_OPACITY = 0.45  # the window's slices: the isosurface stays visible through them
VIEW = (1.0, 1.0, 1.0)  # the camera's direction from the scene's centre: the cutaway octant's side
OFF_TINT = 0.35  # a hidden layer's checkbox: its colour at this strength over white
HEADLESS_WINDOW = "vtkEGLRenderWindow"  # VTK falls back to OSMesa by itself where EGL fails


def prefer_headless_window() -> None:
    """Without a display (no ``DISPLAY`` nor ``WAYLAND_DISPLAY``), make VTK create its EGL render
    window first. VTK ≥ 9.4 picks the window class when one is created, X (GLX) first, and
    logs "bad X server connection" before falling back. ``VTK_DEFAULT_OPENGL_WINDOW`` is VTK's
    documented switch; a value the user set is kept."""
    if os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY"):
        return
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", HEADLESS_WINDOW)


@dataclass
class SceneInputs:
    """What the scene shows: the grid, and the meshes (world coordinates) when they are found."""

    grid: Any
    repaired: tuple[np.ndarray, np.ndarray] | None = None
    original: tuple[np.ndarray, np.ndarray] | None = None
    notes: list[str] = field(default_factory=list)


def load_inputs(path: str | Path) -> SceneInputs:
    """``path``: a result folder (``results/<name>``) or a grid file (its folder's meshes are used
    when present). The repaired mesh is mapped canonical → world; the original is found through
    ``repair.json``'s ``source``."""
    from sdfbake.pipeline.errors import BakeError
    from sdfbake.pipeline.frames import to_world
    from sdfbake.pipeline.grid import load_grid
    from sdfbake.pipeline.meshio import load_mesh

    path = Path(path)
    grid_path = path / "sdf.safetensors" if path.is_dir() else path
    folder = grid_path.parent
    grid = load_grid(grid_path)
    inputs = SceneInputs(grid)
    ply = folder / "repaired.ply"
    if ply.exists():
        V, F = load_mesh(ply)
        inputs.repaired = (to_world(V, np.asarray(grid.world_from_canonical).reshape(4, 4)), F)
    else:
        inputs.notes.append("no repaired.ply beside the grid")
    try:
        source = json.loads((folder / "repair.json").read_text()).get("source")
        inputs.original = load_mesh(source) if source else None
    except (OSError, ValueError, BakeError) as exc:
        inputs.notes.append(f"original mesh not shown: {exc}")
    return inputs


# ---- geometry of the scene ------------------------------------------------------------------------


def field_volume(grid: Any) -> Any:
    """``pv.ImageData`` of signed distance (point data ``'distance'``, world units) over the
    whole domain: the dense lattice when ``N ≤ DENSE_MAX_N``, else every ``s``-th sample."""
    import pyvista as pv

    n = grid.resolution
    h = grid.voxel_size
    if n <= DENSE_MAX_N:
        values, stride = np.asarray(grid.to_dense(), dtype=np.float32), 1
    else:
        stride = -(-n // (SLICE_MAX_SAMPLES - 1))
        ticks = np.arange(0, n + 1, stride)
        values = np.empty((len(ticks),) * 3, np.float32)
        for i, x in enumerate(ticks):  # a slab at a time: bounded memory
            yy, zz = np.meshgrid(ticks, ticks, indexing="ij")
            pts = np.stack([np.full(yy.size, x), yy.ravel(), zz.ravel()], axis=1) * h + grid.origin
            values[i] = grid.sample(pts).reshape(yy.shape)
    vol = pv.ImageData(dimensions=values.shape, spacing=(h * stride,) * 3, origin=tuple(grid.origin))
    vol.point_data["distance"] = values.ravel(order="F")  # VTK: x fastest; ours is [x][y][z]
    return vol


def isosurface(grid: Any, volume: Any | None = None) -> Any:
    """The zero level set as ``pv.PolyData`` (world): contour of the dense field for moderate
    ``N``, per-brick marching cubes (stored bricks that change sign) otherwise."""
    import pyvista as pv

    if grid.resolution <= DENSE_MAX_N:
        vol = volume if volume is not None else field_volume(grid)
        return vol.contour([0.0], scalars="distance", method="flying_edges")
    h = grid.voxel_size
    pieces = []
    for coord, values in grid.bricks():
        if not (values.min() < 0.0 < values.max()):
            continue
        block = pv.ImageData(dimensions=(BRICK + 1,) * 3, spacing=(h,) * 3,
                             origin=tuple(np.asarray(grid.origin) + BRICK * h * np.asarray(coord)))
        block.point_data["distance"] = values.astype(np.float32).ravel(order="F")
        surf = block.contour([0.0], scalars="distance", method="flying_edges")
        if surf.n_points:
            pieces.append(surf)
    if not pieces:
        return pv.PolyData()
    return pv.merge(pieces).clean()


def box_outlines(lo: np.ndarray, size: np.ndarray | float) -> Any:
    """Outlines (12 edges each) of boxes with min corners ``lo`` (n, 3) and edge lengths
    ``size`` (scalar, (n,) or (n, 3)), as one ``pv.PolyData`` of lines (world units)."""
    import pyvista as pv

    lo = np.asarray(lo, dtype=np.float64).reshape(-1, 3)
    size = np.asarray(size, dtype=np.float64)
    size = np.broadcast_to(size[:, None] if size.ndim == 1 else size, lo.shape)
    corners = np.array([[i, j, k] for i in (0, 1) for j in (0, 1) for k in (0, 1)], np.float64)
    pts = (lo[:, None, :] + size[:, None, :] * corners[None]).reshape(-1, 3)
    edges = np.array([[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [1, 3], [4, 6], [5, 7],
                      [0, 4], [1, 5], [2, 6], [3, 7]])  # fmt: skip
    idx = (np.arange(len(lo))[:, None, None] * 8 + edges[None]).reshape(-1, 2)
    lines = np.hstack([np.full((len(idx), 1), 2), idx]).ravel()
    return pv.PolyData(pts, lines=lines) if len(lo) else pv.PolyData()


def far_cells(grid: Any) -> tuple[np.ndarray, np.ndarray]:
    """Min corners (n, 3) and extents (n, 3), world, of the far-field cells: far tiles (clipped
    to the domain where ``B`` is not a multiple of 8) and the far bricks of node tiles."""
    t = grid.tensors
    h, n = grid.voxel_size, grid.resolution
    b_per_axis = n // BRICK
    origin = np.asarray(grid.origin, dtype=np.float64)
    far_tiles = np.argwhere(np.asarray(t["tile_child"]) < 0)  # (k, 3) tile coords
    node_coord = np.asarray(t["node_coord"], dtype=np.int64)
    node, lx, ly, lz = np.nonzero(np.asarray(t["node_child"]) < 0)
    brick = node_coord[node] * TILE + np.stack([lx, ly, lz], axis=1)
    brick = brick[(brick < b_per_axis).all(axis=1)]  # bricks past the domain are padding
    tile_cells = far_tiles * TILE * BRICK
    tile_extent = np.minimum(tile_cells + TILE * BRICK, n) - tile_cells  # cells
    lo = np.vstack([tile_cells * h, brick * BRICK * h]) + origin
    size = np.vstack([tile_extent * h, np.full((len(brick), 3), BRICK * h)])
    return lo, size


def _mesh_polydata(mesh: tuple[np.ndarray, np.ndarray]) -> Any:
    import pyvista as pv

    V, F = mesh
    return pv.PolyData(np.asarray(V, np.float64), np.hstack([np.full((len(F), 1), 3), F]).ravel())


def build_scene(plotter: Any, inputs: SceneInputs, show_far: bool = False, interactive: bool = True
                ) -> dict[str, Any]:
    """Add every layer to ``plotter``; returns name → actor (or list of actors for the slices).

    ``interactive``: plane widgets for the slices and the hover readout (a window); otherwise
    static slices through the centre (an off-screen screenshot)."""
    import pyvista as pv

    grid = inputs.grid
    lo, hi = (np.asarray(b, dtype=np.float64) for b in grid.bounds)
    vol = field_volume(grid)
    iso = isosurface(grid, vol if grid.resolution <= DENSE_MAX_N else None)
    # colour range: symmetric about 0, as deep as the deepest inside point (so the inside spans
    # the whole red half); the outside saturates at that distance
    values = np.asarray(vol.point_data["distance"])
    finite = values[np.isfinite(values)]
    deepest = float(-finite.min()) if finite.size and finite.min() < 0 else 0.0
    c = max(deepest, 4.0 * band_voxels(grid) * grid.voxel_size)
    # mostly ambient: a slice's colours stay close to the colour bar's at any angle to the
    # light, with enough shading left to read the cutaway's faces as a corner
    slice_kw = {"scalars": "distance", "cmap": "RdBu", "clim": (-c, c), "show_scalar_bar": True,
                "ambient": 0.6, "diffuse": 0.4, "specular": 0.0,
                "scalar_bar_args": {"title": "signed distance (world)"}}
    actors: dict[str, Any] = {}
    if interactive:
        if iso.n_points:
            actors["isosurface"] = plotter.add_mesh(iso, color=COLORS["isosurface"], smooth_shading=True)
        actors["slices"] = plotter.add_mesh_slice_orthogonal(vol, opacity=SLICE_OPACITY, **slice_kw)
    else:
        inner, outer = cutaway(vol, iso, pad=2.0 * band_voxels(grid) * grid.voxel_size)
        corner = np.asarray(vol.origin) + inner * np.asarray(vol.spacing)
        if iso.n_points:
            iso = iso.clip_box((corner[0], hi[0], corner[1], hi[1], corner[2], hi[2]),
                               invert=True).extract_surface(algorithm="dataset_surface")
        if iso.n_points:
            actors["isosurface"] = plotter.add_mesh(iso, color=COLORS["isosurface"], smooth_shading=True)
        actors["slices"] = [plotter.add_mesh(f, **slice_kw) for f in cutaway_faces(vol, inner, outer)]
    bricks = box_outlines(np.asarray(grid.brick_coords) * BRICK * grid.voxel_size + lo, BRICK * grid.voxel_size)
    if bricks.n_points:
        actors["bricks"] = plotter.add_mesh(bricks, color=COLORS["bricks"], opacity=0.25, line_width=1)
    far_lo, far_size = far_cells(grid)
    if len(far_lo):
        actors["far"] = plotter.add_mesh(box_outlines(far_lo, far_size), color=COLORS["far"], opacity=0.3)
        actors["far"].SetVisibility(show_far)
    for key in ("repaired", "original"):
        mesh = getattr(inputs, key)
        if mesh is not None:
            actors[key] = plotter.add_mesh(_mesh_polydata(mesh), color=COLORS[key], opacity=0.5)
            actors[key].SetVisibility(False)
    plotter.add_mesh(pv.Box(bounds=(lo[0], hi[0], lo[1], hi[1], lo[2], hi[2])).outline(), color="black")
    _add_toggles(plotter, actors, show_far)
    readout = plotter.add_text(_describe(grid, inputs), position="upper_left", font_size=10, name="readout")
    if interactive:
        _hover_readout(plotter, grid, readout, _describe(grid, inputs))
    plotter.view_vector(VIEW, viewup=(0.0, 1.0, 0.0))  # world is y up (the turntable's convention)
    plotter.reset_camera()
    return actors


def cutaway(volume: Any, iso: Any, pad: float) -> tuple[np.ndarray, np.ndarray]:
    """The cutaway octant as lattice indices (3,) int into ``volume``: its inner corner at the
    centre of the isosurface's bounds, its outer corner at their top padded by ``pad`` (world;
    the domain's when the isosurface is empty), both clipped to the lattice. The cut faces stop
    at the outer corner: reaching the domain's edge, they would hide most of the surface."""
    bounds = np.asarray(iso.bounds if iso.n_points else volume.bounds, dtype=np.float64)
    origin, spacing = np.asarray(volume.origin), np.asarray(volume.spacing)
    top = np.asarray(volume.dimensions) - 1

    def index(p: np.ndarray) -> np.ndarray:
        return np.clip(np.rint((p - origin) / spacing), 0, top).astype(int)

    return index(0.5 * (bounds[0::2] + bounds[1::2])), index(bounds[1::2] + pad)


def cutaway_faces(volume: Any, inner: np.ndarray, outer: np.ndarray) -> list[Any]:
    """The three faces of the cutaway octant, lattice indices ``inner`` to ``outer`` (3,) of
    ``volume``: for each axis, the plane through ``inner`` over the other two axes' ranges.
    Each is a flat ``pv.ImageData`` carrying the volume's ``'distance'`` samples."""
    faces = []
    for axis in range(3):
        voi = [int(v) for pair in zip(inner, outer, strict=True) for v in pair]
        voi[2 * axis + 1] = int(inner[axis])  # one sample thick along this axis
        faces.append(volume.extract_subset(voi))
    return faces


def _describe(grid: Any, inputs: SceneInputs) -> str:
    head = (f"{Path(str(grid.path)).name}: N={grid.resolution}, h={grid.voxel_size:.4g}, "
            f"{grid.n_bricks} bricks")
    return "\n".join([head, *inputs.notes])


def _add_toggles(plotter: Any, actors: dict[str, Any], show_far: bool) -> None:
    """One checkbox per layer, stacked at the bottom left, each with its label."""
    size, y = 24, 10
    for name in ("isosurface", "slices", "bricks", "far", "repaired", "original"):
        if name not in actors:
            continue
        targets = actors[name] if isinstance(actors[name], list) else [actors[name]]
        visible = bool(targets[0].GetVisibility()) if targets else False

        def toggle(state: bool, targets: list[Any] = targets) -> None:
            for a in targets:
                a.SetVisibility(state)

        plotter.add_checkbox_button_widget(toggle, value=visible, position=(10, y), size=size,
                                           border_size=2, color_on=COLORS[name],
                                           color_off=_tint(COLORS[name], OFF_TINT))
        plotter.add_text(name, position=(10 + size + 6, y + 3), font_size=9, name=f"label-{name}")
        y += size + 6


def _tint(color: str, strength: float) -> tuple[float, float, float]:
    """``color`` (``#rrggbb``) at ``strength`` over white, RGB in [0, 1]."""
    rgb = np.array([int(color[i:i + 2], 16) for i in (1, 3, 5)]) / 255.0
    return tuple(float(v) for v in 1.0 - strength * (1.0 - rgb))


def _hover_readout(plotter: Any, grid: Any, readout: Any, header: str) -> None:
    """Show the stored distance at the point under the mouse (cell picker on visible actors)."""
    import vtk

    picker = vtk.vtkCellPicker()
    picker.SetTolerance(0.0005)

    def on_move(iren: Any, _event: str) -> None:
        x, y = iren.GetEventPosition()
        if not picker.Pick(x, y, 0, plotter.renderer) or picker.GetCellId() < 0:
            return
        p = np.array(picker.GetPickPosition(), dtype=np.float64)
        d = float(grid.sample(p[None])[0])
        text = (f"{header}\n({p[0]:.4g}, {p[1]:.4g}, {p[2]:.4g}): d = {d:.4g} "
                f"({d / grid.voxel_size:.3g} voxels)")
        readout.SetText(2, text) if hasattr(readout, "SetText") else readout.SetInput(text)
        plotter.render()

    plotter.iren.add_observer("MouseMoveEvent", on_move)


def inspect(path: str | Path, screenshot: str | Path | None = None, show_far: bool = False) -> Path | None:
    """Open the inspection window for a result folder or grid file; with ``screenshot``, render
    the same scene off-screen to that PNG instead and return its path."""
    import pyvista as pv

    if screenshot is None and not (os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")):
        from sdfbake.pipeline.errors import BakeError

        raise BakeError(path, "inspect", "no display to open a window on (DISPLAY is not set)",
                        "use --screenshot out.png to render the scene off-screen")
    inputs = load_inputs(path)
    if screenshot is not None:
        from sdfbake.pipeline.atomic import atomic_path

        prefer_headless_window()
        plotter = pv.Plotter(off_screen=True, window_size=WINDOW)
        build_scene(plotter, inputs, show_far=show_far, interactive=False)
        out = Path(screenshot)
        with atomic_path(out, suffix=".png") as tmp:
            plotter.screenshot(str(tmp))
        plotter.close()
        log.info("screenshot → %s", out)
        return out
    plotter = pv.Plotter(window_size=WINDOW, title=f"sdfbake inspect {path}")
    build_scene(plotter, inputs, show_far=show_far, interactive=True)
    plotter.show()
    return None
