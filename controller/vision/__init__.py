"""Vision: preprocess -> segment -> recognise (fd | svm | fused) -> pose (msm | fft).

Pure functions over numpy arrays; units px and degrees; image frame x right,
y down, origin at the centre of the top-left pixel (DESIGN.md §2).

Public API (others call it; keep it stable):

- ``controller.vision.library.load_library(dir) -> Library``: one NAME.png per
  part (+ optional parts.toml). ``Library.parts`` (LibraryPart: name, image,
  region, fd, signature, symmetry k, mirror_symmetric, height_mm, radius_mm,
  grip_offset_mm, material), ``Library.names``, ``Library[name]``,
  ``Library.content_hash`` (SHA-256 of the PNGs + parts.toml). Bad library ->
  ``LibraryError`` (a UserError) naming the file.
- ``controller.vision.preprocess.segment(gray) -> list[Region]``: Region has
  bbox (x0, y0, w, h), mask (bool, bbox-sized filled silhouette), coverage
  (float soft silhouette), contour_px (Nx2 sub-pixel, CCW on screen),
  centroid_px (sub-pixel area centroid), area_px, radius_px,
  pixel_centroid_px, edge_px (Canny edge pixels), flags ("touches_border",
  "touching_parts"). Uniform or non-image input -> ``ImageError``.
- ``controller.vision.pipeline.Acquirer(library, method="fd", pose="fft",
  targets=(), **recogniser_options)``, called as ``acquirer(gray, name) ->
  Acquisition`` (builds the recogniser once; svm/fused take ``model=PATH``), and
  the one-shot ``acquire(image, library, ...)``. ``Acquisition.to_json(image)``
  is DESIGN.md §3's acquire object; ``Acquisition.parts`` are AcquiredPart
  (label | None, score, centroid_px, angle_deg, symmetry, scale, radius_px,
  area_px, flipped, role, flags, plus the Region and the recogniser's
  distances). Unknown regions and touching parts: label None, pose None.
- Recognisers plug in through ``controller.vision.recognition.METHOD_MODULES``:
  a module with ``make_recogniser(library, **options)`` returning
  ``f(region, gray) -> Recognition(label | None, score in [0, 1], distances)``.
  ``controller.vision.fd`` is the paper's FD method; its ``distances`` are the
  per-part least-squares FD distances (the fused method reuses them). A module
  may also offer ``make_batch_recogniser(library, **options)`` returning
  ``f(regions, gray) -> list[Recognition]`` (all regions of an image in one
  call: one FD distance matrix, one SVM call); ``recognition.get_batch_recogniser``
  gives that or loops over the per-region one. The Acquirer uses it.
- Pose: ``controller.vision.pose_fft.estimate_pose`` (default, FFT circular
  cross-correlation of polar area signatures + sub-sample refinement) and
  ``controller.vision.pose_msm.estimate_pose`` (the paper's modulus-shift
  matching), both ``(region, part) -> PoseEstimate(angle_deg in [0, 360/k),
  scale, flipped, centroid_px, residual, ambiguous)``;
  ``pose_fft.estimate_poses(regions, parts) -> list[PoseEstimate]`` does all
  regions of an image at once.
- Features: ``controller.vision.features.features_of(gray, views) -> (n, d)``
  (``part_features`` of each PartView, HOG and GLCM computed for all at once).
- Overlay: ``controller.vision.overlay.draw_overlay(gray, acquisition) -> BGR``.

Measured by bench/vision.py (65 rendered 500x500 workspaces, light table):
fd+fft angle error of asymmetric parts median 0.03 deg, p95 0.15, max 0.22;
centroid median 0.04 px; scale median 0.05 %; FD recognition 100 % on the
distinct contours. fd+msm: angle median 2.6 deg (it fails on non-star-shaped
parts, as its polar sort implies).
"""
