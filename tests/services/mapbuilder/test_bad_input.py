"""Bad drives fail with a reason that names the problem, before anything is written."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pyarrow.feather as feather
import pytest

from priormap.errors import InvalidArgument, NotFound, PriormapError
from priormap_mapbuilder.builder import BuilderEnvironment, IngestOptions, build_drive
from tests.services.mapbuilder.conftest import CAMS

OPTIONS = IngestOptions(reconstruction="oracle", features="none", cameras=CAMS, frames_per_chunk=3)


def _log(world: Path) -> Path:
    return sorted((world / "train").iterdir())[0]


def _env(world: Path, tmp_path: Path, **kwargs: object) -> BuilderEnvironment:
    return BuilderEnvironment(data_roots=(world,), pca_dir=tmp_path / "pca", **kwargs)  # type: ignore[arg-type]


def test_missing_camera(world_copy: Path, tmp_path: Path) -> None:
    log = _log(world_copy)
    for image in (log / "sensors" / "cameras" / "ring_side_left").iterdir():
        image.unlink()
    with pytest.raises(NotFound, match="ring_side_left"):
        build_drive(log, OPTIONS, _env(world_copy, tmp_path))


def test_missing_frame(world_copy: Path, tmp_path: Path) -> None:
    log = _log(world_copy)
    images = sorted((log / "sensors" / "cameras" / "ring_front_left").iterdir())
    images[3].unlink()
    with pytest.raises(NotFound, match="ring_front_left"):
        build_drive(log, OPTIONS, _env(world_copy, tmp_path))


def test_corrupt_image(world_copy: Path, tmp_path: Path) -> None:
    log = _log(world_copy)
    image = sorted((log / "sensors" / "cameras" / "ring_front_right").iterdir())[4]
    image.write_bytes(b"\xff\xd8 not a jpeg")
    with pytest.raises(InvalidArgument, match=image.name):
        build_drive(log, OPTIONS, _env(world_copy, tmp_path))


def test_nan_pose(world_copy: Path, tmp_path: Path) -> None:
    log = _log(world_copy)
    path = log / "city_SE3_egovehicle.feather"
    table = feather.read_table(path).to_pandas()
    table.loc[2, "tx_m"] = np.nan
    feather.write_feather(table, path)
    with pytest.raises(InvalidArgument, match="NaN"):
        build_drive(log, OPTIONS, _env(world_copy, tmp_path))


def test_path_outside_the_data_roots(world: Path, world_copy: Path, tmp_path: Path) -> None:
    with pytest.raises(InvalidArgument, match="outside the configured data roots"):
        build_drive(_log(world_copy), OPTIONS, _env(world, tmp_path))
    with pytest.raises(InvalidArgument, match="outside"):
        build_drive(
            world / "train" / ".." / ".." / _log(world_copy).relative_to(world_copy.parent),
            OPTIONS,
            _env(world, tmp_path),
        )


def test_symlink_escaping_a_root_is_refused(world: Path, tmp_path: Path) -> None:
    root = tmp_path / "root" / "train"
    root.mkdir(parents=True)
    (root / "evil").symlink_to(_log(world))
    with pytest.raises(InvalidArgument, match="outside"):
        build_drive(root / "evil", OPTIONS, _env(tmp_path / "root", tmp_path))


def test_unknown_city(world: Path, tmp_path: Path) -> None:
    with pytest.raises(InvalidArgument, match="city"):
        build_drive(_log(world), OPTIONS, _env(world, tmp_path, cities=("PIT", "MIA")))


def test_unknown_backend_names() -> None:
    with pytest.raises(PriormapError, match="backend"):
        IngestOptions(reconstruction="colmap")
    with pytest.raises(PriormapError, match="features"):
        IngestOptions(features="clip")
