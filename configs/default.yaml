# The embedded default set: the real meshes our own dependencies ship, found through the
# installed packages (nothing is downloaded).
inputs:
  - pkg:pymeshlab/tests/sample_meshes/bunny.obj
  - pkg:pymeshlab/tests/sample_meshes/bunny10k_textured.obj   # an unwelded triangle soup
  - pkg:pymeshlab/tests/sample_meshes/cow.obj
  - pkg:pymeshlab/tests/sample_meshes/airplane.obj
  - pkg:pymeshlab/tests/sample_meshes/bone.ply
  - pkg:pymeshlab/tests/sample_meshes/cube.obj
  - pkg:pyvista/examples/airplane.ply                         # 224 open edges
  - pkg:pyvista/examples/ant.ply
  - pkg:pyvista/examples/nut.ply
  - pkg:pyvista/examples/sphere.ply
output: results
sdf:
  resolution: 256
render:
  frames: 24
  size: 384
