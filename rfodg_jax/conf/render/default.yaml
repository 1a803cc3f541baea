# The rendering stage: RGB (and optional depth) frames of the camera (sensors.camera sets the
# resolution, intrinsics, mount and trigger), ray-marched through the textured heightfield.
enabled: true             # false: no frames (image_name stays null)
depth: false              # also write 16-bit depth PNGs (z-depth in the optical frame) and depth_name
depth_scale_m: 0.001      # metres per depth count: 0.001 = millimetres (ROS 16UC1); 0 = no measurement
march_steps: 16           # samples over the stretch of a ray that can meet terrain (see README: Rendering)
refine_steps: 6           # bisections of the step that crosses the surface
march: auto               # ray-march loop form, the same image either way: early_exit (auto on CPU) or unrolled (auto on GPU)
max_depth_m: 5000.0       # rays longer than this see sky
sky_rgb: [0.80, 0.86, 0.93]
batch_frames: null        # frames per device call (≈ 6 MB of device memory per 320×240 frame); null: 64 on CPU, 1024 on GPU at 320×240, fewer for larger images
vmap_frames: null         # frames rendered side by side; null: 1 on CPU (cache-friendly), batch_frames on GPU
png_workers: 0            # PNG encoder threads; 0: one per CPU core
png_compression: 1        # OpenCV PNG compression 0-9 (lossless at every level; 1 is fast)
# Appearance variation for robust training sets: each off by default; when on, drawn per flight
# (uniform in [lo, hi], reproducible from seed and flight_id) and recorded in manifest.json flights[].appearance.
appearance:
  sun:        # Lambert shading of the DEM's relief, on top of the orthophoto
    enabled: false
    azimuth_deg: [0.0, 360.0]     # clockwise from north
    elevation_deg: [25.0, 75.0]
    ambient: 0.35                 # flat ground keeps its brightness; fully shaded slopes keep this share
  season:     # colour grade: hue rotation and saturation scaling of the chroma (YIQ)
    enabled: false
    hue_shift_deg: [-15.0, 15.0]
    saturation: [0.6, 1.3]
  haze:       # Koschmieder: transmission exp(-3.912 d / visibility) toward the haze colour
    enabled: false
    visibility_km: [2.0, 20.0]
    rgb: [0.78, 0.80, 0.84]
  exposure:   # out = clip(in · 2^ev) ^ (1 / gamma)
    enabled: false
    ev: [-0.7, 0.7]
    gamma: [0.8, 1.25]
  noise:      # Gaussian sensor noise, σ on [0, 1] values, drawn afresh per frame and pixel
    enabled: false
    sigma: [0.005, 0.03]
