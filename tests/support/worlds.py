"""Small synthetic worlds shared by tests of different packages."""

from __future__ import annotations

from priormap_apps.world.generate import WorldConfig
from priormap_apps.world.sensors import LidarModel

# Four short drives 2 s a frame apart (so each covers ~50 m), tiny images and LiDAR, with one scheduled
# change of each kind: about 2 s to render.
CHANGED_WORLD = WorldConfig(
    seed=3,
    num_logs=4,
    num_frames=4,
    width_px=32,
    frame_rate_hz=0.5,
    changes=True,
    lidar=LidarModel(num_beams=16, num_azimuths=256),
)
