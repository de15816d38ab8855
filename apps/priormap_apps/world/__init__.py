"""Synthetic multi-traversal world generator that writes Argoverse 2 sensor-dataset logs.

On-disk contract (`priormap world generate --out DIR`), generator version 1.1.0:

- `DIR/<split>/<log_id>/` is an AV2 sensor log (`split` is `train` or `val`, `log_id` a UUID):
  `sensors/cameras/<ring_cam>/<timestamp_ns>.jpg` for the 7 ring cameras,
  `sensors/lidar/<timestamp_ns>.feather`, `city_SE3_egovehicle.feather`,
  `calibration/{intrinsics,egovehicle_SE3_sensor}.feather`, `annotations.feather` and
  `map/log_map_archive_<log_id>____SYN_city_<n>.json` plus a flat ground-height raster and its
  `img_Sim2_city.json`. All sensors of a frame share one timestamp (10 Hz by default). Images are ideal
  pinhole images (k1 = k2 = k3 = 0). LiDAR points are in the ego frame, all cast from `up_lidar`,
  `offset_ns` = 0.
- `DIR/<split>/<log_id>/synthetic/depth/<ring_cam>/<timestamp_ns>.png`: 16-bit grey PNG, same size as the
  image, depth along the camera's optical axis (camera z) in millimetres, rounded; 0 means no surface
  (sky) or a depth of 65.535 m or more.
- `DIR/<split>/<log_id>/synthetic/semantic/<ring_cam>/<timestamp_ns>.png`: 8-bit grey PNG of class ids
  (`priormap_apps.world.scene.CLASS_NAMES`; 0 = sky).
- `DIR/world.json`: `generator`, `generator_version`, `seed`, `city_name` (the AV2 city code `SYN`),
  `city_long_name`, `city_bounds_m`, `classes` (id as a string -> name), `cameras`, `frame_rate_hz`,
  `depth_png`, `semantic_png`, `config` (the full `WorldConfig`), and `logs`: a list of `log_id`, `split`,
  `start_timestamp_ns`, `end_timestamp_ns`, `num_frames`, `route_nodes`, in time order.
- With `--changes` (`WorldConfig.changes`, see `changes.py`) the city changes between logs and world.json
  also holds `changes`: per change `change_id`, `kind` (`barrier`, `divider_removed`, `building`,
  `parked_row`), `region_xy_m` (4 counter-clockwise city-frame corners), `from_time_ns` (the change exists in
  the logs starting at or after it; null for `parked_row`), `present_in_logs` (`parked_row`: the log ids
  where it is present; else null), `tile_keys` (the 50 m tiles [floor(x / 50), floor(y / 50)] the region
  overlaps), and `logs_changed` / `logs_original`: the logs whose ego passes within 30 m of the region,
  split by the state they see. Log ids are those of the logs written. The class table then also lists the
  change classes (`scene.CHANGE_CLASS_NAMES`) and each log's vector map is the map at its start. Without
  changes none of this appears, and the files are those of a world generated before changes existed.

The same `WorldConfig` gives byte-identical files.
"""
