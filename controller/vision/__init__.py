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
- ``controller.vision.pipeline.acquire(image, library, *, method="fd", pose="fft",
  targets=(), **recogniser_options) -> Acquisition``;
  ``Acquisition.to_json()`` is DESIGN.md §3's acquire object (without "image",
  which the caller adds).
- Recognisers plug in through ``controller.vision.recognition.METHOD_MODULES``:
  a module with ``make_recogniser(library, **options)`` returning
  ``f(region, gray) -> Recognition(label | None, score in [0, 1], distances)``.
  ``controller.vision.fd`` is the paper's FD method; its ``distances`` are the
  per-part least-squares FD distances (the fused method reuses them).
- Pose: ``controller.vision.pose_fft.estimate_pose`` (default, FFT circular
  cross-correlation of polar area signatures + sub-sample refinement) and
  ``controller.vision.pose_msm.estimate_pose`` (the paper's modulus-shift
  matching), both ``(region, part) -> PoseEstimate``.
"""
