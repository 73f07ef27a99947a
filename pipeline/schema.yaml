$schema: "https://json-schema.org/draft/2020-12/schema"
title: sdfbake configuration
description: Every key of a bake. Defaults here and in sdfbake.pipeline.config must agree (tested).
type: object
additionalProperties: false
properties:
  inputs:
    description: >
      Meshes to bake: files, folders, globs, manifests (a .txt file, one path a line), or
      package resources written "pkg:<package>/<path inside it>" (e.g. pkg:pymeshlab/tests/sample_meshes/bunny.obj).
    type: array
    items: {type: string}
    default: []
  output:
    description: Folder that receives results/<name>/... and summary.csv.
    type: string
    default: results
  stop_after:
    description: >-
      Last stage of the chain repair → sdf → tile → samples → turntable → validate (the report is
      always written). samples runs only with samples.enabled; turntable and validate do not wait for it.
    enum: [repair, sdf, tile, samples, turntable, validate]
    default: validate
  batch:
    type: object
    additionalProperties: false
    default: {}
    properties:
      jobs:
        description: >
          What one workflow job runs. chain = every stage of one mesh in one warm process
          (each stage still forks its own supervised process; `sdfbake bake` forks those
          processes from one server that has imported what the stages need, so the imports
          are paid once a bake, not once a mesh); stage =
          one job per mesh and stage, each with its own threads, mem_mb and runtime (what a
          cluster scheduler should see). auto = stage when `sdfbake bake` passes an
          --executor other than local to Snakemake, chain otherwise; set stage for a cluster
          profile run through plain `snakemake`.
        type: string
        enum: [auto, chain, stage]
        default: auto
      shard_size:
        description: >
          Meshes per job. 0 = automatic: one job per mesh for up to auto_shard_above meshes
          (batch.jobs says whether per stage or per chain), shards of 200 meshes above (a
          cluster then sees tens of jobs, not thousands).
        type: integer
        minimum: 0
        default: 0
      auto_shard_above:
        description: With shard_size 0, batches larger than this are sharded.
        type: integer
        minimum: 1
        default: 500
  limits:
    type: object
    additionalProperties: false
    default: {}
    description: A stage that exceeds its wall-clock limit or the memory limit is killed and recorded as failed.
    properties:
      repair_s:
        description: Wall-clock limit of the repair stage, seconds (fTetWild has its own, smaller one).
        type: number
        exclusiveMinimum: 0
        default: 900
      sdf_s:
        description: Wall-clock limit of the sdf stage, seconds.
        type: number
        exclusiveMinimum: 0
        default: 3600
      tile_s:
        description: Wall-clock limit of the tile stage, seconds.
        type: number
        exclusiveMinimum: 0
        default: 900
      turntable_s:
        description: Wall-clock limit of the turntable stage, seconds.
        type: number
        exclusiveMinimum: 0
        default: 1800
      validate_s:
        description: Wall-clock limit of the validate stage, seconds.
        type: number
        exclusiveMinimum: 0
        default: 1800
      samples_s:
        description: Wall-clock limit of the samples stage, seconds.
        type: number
        exclusiveMinimum: 0
        default: 900
      mem_mb:
        description: Resident memory limit of any stage (the process and its workers), MB; 0 = sdf.mem_budget_mb. A chain job's stage counts the libraries it inherits from the chain's process (about 0.2 GB).
        type: integer
        minimum: 0
        default: 0
  repair:
    type: object
    additionalProperties: false
    default: {}
    properties:
      padding:
        description: Empty margin kept on each side when fitting the mesh into the unit cube (fraction of the cube).
        type: number
        minimum: 0.0
        maximum: 0.4
        default: 0.05
      merge_tolerance:
        description: Vertices closer than this fraction of the bounding-box diagonal are merged.
        type: number
        minimum: 0.0
        default: 1.0e-6
      max_hole_edges:
        description: Holes whose boundary has at most this many edges are closed by pymeshlab.
        type: integer
        minimum: 0
        default: 200
      tetwild:
        description: Wrap with fTetWild (pytetwild) when cleaning does not give a watertight manifold.
        type: boolean
        default: true
      tetwild_timeout_s:
        description: Wall-clock limit for the fTetWild fallback, seconds.
        type: number
        exclusiveMinimum: 0
        default: 300
      tetwild_edge_length:
        description: fTetWild target edge length, fraction of the bounding-box diagonal.
        type: number
        exclusiveMinimum: 0
        default: 0.02
      winding:
        description: >-
          When cleaning leaves boundary edges, bake straight from the cleaned mesh (every
          triangle kept, winding-number sign) if the winding number separates inside from
          outside clearly (winding_min_clear); fTetWild only when it is ambiguous.
        type: boolean
        default: true
      winding_min_clear:
        description: >-
          Fraction of probe points (winding_probe_distance off the cleaned surface, both sides)
          whose generalized winding number is clear (its fractional part below 0.2 or above 0.8)
          that the winding path needs.
        type: number
        minimum: 0.0
        maximum: 1.0
        default: 0.99
      winding_probe_distance:
        description: Distance of the winding-number probes from the surface, canonical units (the unit cube; 0.01 is 2.6 voxels at 256³).
        type: number
        exclusiveMinimum: 0
        default: 0.01
      winding_probes:
        description: Number of winding-number probe points (area-uniform on the cleaned mesh, half on each side).
        type: integer
        minimum: 100
        default: 20000
  sdf:
    type: object
    additionalProperties: false
    default: {}
    properties:
      resolution:
        description: Cells per axis of the canonical unit cube (a multiple of 8, 64 … 4096).
        type: integer
        minimum: 64
        maximum: 4096
        multipleOf: 8
        default: 256
      band_voxels:
        description: Half-width of the stored narrow band, in voxels.
        type: number
        exclusiveMinimum: 0
        default: 3.0
      far_min_step_voxels:
        description: A 64³ tile is kept as one far-field value only if its bound is at least this many voxels.
        type: number
        minimum: 0
        default: 8.0
      engine:
        description: >-
          Exact-distance engine. native = the compiled narrow-band kernel (docs/BAKE.md): exact
          distances within band + √3 voxels, winding-number signs, threads. libigl = per-point
          AABB queries and fast-winding-number signs in worker processes (the slow reference).
        enum: [native, libigl]
        default: native
      workers:
        description: Threads (native) or worker processes (libigl) of the sdf stage; 0 = all cores.
        type: integer
        minimum: 0
        default: 0
      mem_budget_mb:
        description: A bake whose estimated peak memory exceeds this fails before it starts.
        type: integer
        minimum: 16
        default: 8192
      open_surfaces:
        description: >-
          What to do with a mesh that encloses no volume (flat, or open with an ambiguous
          winding number): refuse = a repair error (fTetWild still wraps ambiguous open meshes
          when repair.tetwild is on); shell = keep the cleaned surface and bake it as a thin
          solid, |unsigned distance| − shell_thickness_voxels / 2.
        enum: [refuse, shell]
        default: refuse
      shell_thickness_voxels:
        description: Thickness of the solid an open surface becomes with open_surfaces = shell, voxels.
        type: number
        exclusiveMinimum: 0
        default: 1.5
  tile:
    type: object
    additionalProperties: false
    default: {}
    properties:
      bits:
        description: Quantization bits per stored sample.
        enum: [8, 16]
        default: 8
      vdb:
        description: Also write sdf.vdb through OpenVDB.
        type: boolean
        default: true
  render:
    type: object
    additionalProperties: false
    default: {}
    properties:
      frames:
        description: Turntable frames.
        type: integer
        minimum: 1
        default: 36
      size:
        description: Image width and height, pixels.
        type: integer
        minimum: 8
        maximum: 8192
        default: 512
      elevation:
        description: Camera elevation above the equator, degrees.
        type: number
        default: 20.0
      fov:
        description: Vertical field of view, degrees (perspective camera).
        type: number
        exclusiveMinimum: 0
        exclusiveMaximum: 180
        default: 35.0
      mode:
        description: frustum (recursive frustum tracing) or pixel (per-pixel sphere tracing).
        enum: [frustum, pixel]
        default: frustum
      ambient_occlusion:
        description: Shade with ambient occlusion sampled from the field within the band.
        type: boolean
        default: true
      samples:
        description: "Anti-aliasing: 1, or 4 rotated-grid samples on the pixels of coverage and shading edges (colour only; depth, normals and masks stay the pixel centre's)."
        enum: [1, 4]
        default: 4
      outputs:
        description: "What the turntable writes besides render.json: png (frames), exr (frames with depth, normals and query counts, float32; 2.5 MB a 512² frame), sheet (contact sheet), gif, heatmap (pixel queries of frame 0)."
        type: array
        items:
          enum: [png, exr, sheet, gif, heatmap]
        uniqueItems: true
        default: [png, sheet, gif, heatmap]
      exr_compression:
        description: EXR compression of the exr frames (OpenEXR's codecs; none is fastest, zip the smallest lossless of the fast ones).
        enum: [none, rle, zip, zips, piz, dwaa]
        default: zip
  validate:
    type: object
    additionalProperties: false
    default: {}
    properties:
      min_iou:
        description: Minimum silhouette IoU against the reference mesh render, per frame.
        type: number
        default: 0.98
      max_depth_p99_voxels:
        description: Largest allowed 99th percentile of depth error where both hit, voxels.
        type: number
        default: 1.0
      max_field_error_voxels:
        description: Largest allowed field error in the stored band, voxels.
        type: number
        default: 0.5
      max_sign_error_rate:
        description: Largest allowed fraction of sign errors beyond one voxel from the surface.
        type: number
        default: 0.001
      samples:
        description: Field-check sample points per mesh.
        type: integer
        minimum: 100
        default: 20000
      frames:
        description: "Turntable frames compared with the reference renders, evenly spaced from frame 0 (0: all). On the demo set 12, 8, 6, 4 or 2 of 24 give the same verdicts as all 24, and move the worst-frame metrics of the meshes that pass by at most 0.0025 IoU and 0.13 voxel of depth p99 (BENCHMARKS.md, validation)."
        type: integer
        minimum: 0
        default: 12
  samples:
    type: object
    additionalProperties: false
    default: {}
    description: Training samples (points and exact signed distances) per mesh, docs/DATASETS.md.
    properties:
      enabled:
        description: Run the samples stage (after tile) and write samples.npz per mesh.
        type: boolean
        default: false
      near:
        description: Points drawn on the repaired surface (area-weighted) and moved by a Gaussian, split evenly over sigmas.
        type: integer
        minimum: 0
        default: 250000
      uniform:
        description: Points drawn uniformly in the sampling box of the normalization (docs/DATASETS.md).
        type: integer
        minimum: 0
        default: 25000
      sigmas:
        description: Standard deviations of the near points' offsets (per axis), in sigma_unit.
        type: array
        items: {type: number, exclusiveMinimum: 0}
        minItems: 1
        default: [0.0025, 0.00025]
      sigma_unit:
        description: "sphere: fractions of the bounding sphere's radius; voxels: voxels of the bake (1 / sdf.resolution of the canonical cube)."
        enum: [sphere, voxels]
        default: sphere
      seed:
        description: Seed of the draws (mixed with the source file's SHA-256, so meshes differ); the same seed gives the same bytes.
        type: integer
        minimum: 0
        default: 0
      normalization:
        description: "Frame of points and distances: unit_sphere (bounding-box centre at 0, farthest vertex at 1), unit_cube (bounding-box centre at 0, longest side 1), world (the source's units)."
        enum: [unit_sphere, unit_cube, world]
        default: unit_sphere
      gradients:
        description: Also store each point's unit gradient of the signed distance (float32, 12 B a sample).
        type: boolean
        default: false
  dataset:
    type: object
    additionalProperties: false
    default: {}
    description: OUT/dataset.csv, one row a mesh, written with the batch summary.
    properties:
      split_train:
        description: Fraction of meshes in the train split (by a hash of the source path, so a mesh keeps its split when others are added).
        type: number
        minimum: 0
        maximum: 1
        default: 0.8
      split_val:
        description: Fraction of meshes in the val split; test takes the rest (split_train + split_val <= 1).
        type: number
        minimum: 0
        maximum: 1
        default: 0.1
