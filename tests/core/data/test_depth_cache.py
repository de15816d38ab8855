"""The per-sweep sparse-depth cache: exact reuse, no projection on a hit, and misses that must miss."""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from av2.utils.io import read_feather

from priormap.data import av2_reader, depth, depth_cache
from priormap.data.augment import BevAugConfig, ImageAugConfig
from priormap.data.av2_reader import AV2Reader, ReaderConfig
from priormap.data.dataset import AV2Dataset, DatasetConfig, collate
from priormap.data.depth_cache import CameraDepthInputs, DepthCache
from priormap.data.samples import Sample, SparseDepth
from priormap.data.splits import SampleKey
from priormap.errors import InvalidArgument
from priormap_apps.bench.data import time_depth_cache

from .av2_fixture import LIDAR_TS, LOG_ID, annotated_timestamps, make_log_copy

MOVING_TS = annotated_timestamps()[120]  # the ego drives here, so motion compensation matters
SWEEPS = (LIDAR_TS, annotated_timestamps()[1], MOVING_TS)
LIGHT = ReaderConfig(read_map=False, read_boxes=False)


@pytest.fixture(scope="module")
def root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return make_log_copy(tmp_path_factory.mktemp("cache"), extra_sweeps=1, also_at=(MOVING_TS,))


def cached(cache_dir: Path, config: ReaderConfig = LIGHT) -> ReaderConfig:
    return ReaderConfig(
        read_images=config.read_images,
        read_map=config.read_map,
        read_boxes=config.read_boxes,
        depth_cache_dir=cache_dir,
    )


class Counter:
    """Counts the reader's sweep reads and projections (wrapping the real ones)."""

    def __init__(self, monkeypatch: pytest.MonkeyPatch) -> None:
        self.projections = 0
        self.sweep_reads = 0
        project, read = av2_reader.project_to_camera, AV2Reader.lidar_points

        def counting_project(*args: object, **kwargs: object) -> SparseDepth:
            self.projections += 1
            return project(*args, **kwargs)  # type: ignore[arg-type]

        def counting_read(reader: AV2Reader, log_id: str, timestamp_ns: int) -> np.ndarray:
            self.sweep_reads += 1
            return read(reader, log_id, timestamp_ns)

        monkeypatch.setattr(av2_reader, "project_to_camera", counting_project)
        monkeypatch.setattr(AV2Reader, "lidar_points", counting_read)

    def reset(self) -> None:
        self.projections = self.sweep_reads = 0


def assert_same_depth(a: Sample, b: Sample) -> None:
    for cam_a, cam_b in zip(a.cameras, b.cameras, strict=True):
        assert cam_a.depth is not None and cam_b.depth is not None
        assert cam_a.depth.uv_px.dtype == cam_b.depth.uv_px.dtype == np.float32
        np.testing.assert_array_equal(cam_a.depth.uv_px, cam_b.depth.uv_px)
        np.testing.assert_array_equal(cam_a.depth.depth_m, cam_b.depth.depth_m)
        np.testing.assert_array_equal(cam_a.depth.to_dense(), cam_b.depth.to_dense())


def read(root: Path, config: ReaderConfig, timestamp_ns: int = LIDAR_TS) -> Sample:
    return AV2Reader(root, "train", config).read_sample(LOG_ID, timestamp_ns)


def test_cached_reads_equal_uncached_reads_with_augmentation(root: Path, tmp_path: Path) -> None:
    keys = [SampleKey("train", LOG_ID, t) for t in SWEEPS]
    config = DatasetConfig(
        image=ImageAugConfig(96, 64, (1.0, 1.3), 0.5), bev=BevAugConfig(), train=True, seed=3
    )
    plain = AV2Dataset([AV2Reader(root, "train", LIGHT)], keys, config)
    cold = AV2Dataset([AV2Reader(root, "train", cached(tmp_path))], keys, config)
    warm = AV2Dataset([AV2Reader(root, "train", cached(tmp_path))], keys, config)
    for dataset in (plain, cold, warm):
        dataset.set_epoch(1)
    for index in range(len(keys)):
        expected = plain[index]
        for sample in (cold[index], warm[index]):
            assert_same_depth(sample, expected)
            np.testing.assert_array_equal(collate([sample]).depth.numpy(), collate([expected]).depth.numpy())
        raw = read(root, cached(tmp_path), keys[index].timestamp_ns)
        assert_same_depth(raw, read(root, LIGHT, keys[index].timestamp_ns))
    assert len(list(tmp_path.glob(f"{LOG_ID}/*.npz"))) == len(SWEEPS)


def test_a_hit_neither_reads_nor_projects_the_sweep(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    counter = Counter(monkeypatch)
    first = read(root, cached(tmp_path))
    assert (counter.sweep_reads, counter.projections) == (1, 7)
    counter.reset()
    second = read(root, cached(tmp_path))  # a new reader: nothing is kept in memory
    assert (counter.sweep_reads, counter.projections) == (0, 0)
    assert_same_depth(first, second)


def test_without_images_a_hit_matches_too(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    no_images = ReaderConfig(read_images=False, read_map=False, read_boxes=False)
    expected = read(root, no_images, MOVING_TS)
    read(root, cached(tmp_path, no_images), MOVING_TS)
    counter = Counter(monkeypatch)
    assert_same_depth(read(root, cached(tmp_path, no_images), MOVING_TS), expected)
    assert counter.projections == 0


def truncate(path: Path) -> None:
    path.write_bytes(path.read_bytes()[: path.stat().st_size // 2])


def flip_a_byte(path: Path) -> None:
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF  # inside the point arrays: the zip's CRC fails
    path.write_bytes(bytes(data))


def wrong_arrays(path: Path) -> None:
    with np.load(path) as entry:
        arrays = dict(entry)
    arrays["depth_m"] = -arrays["depth_m"]  # right key, invalid content
    np.savez(path, **arrays)


@pytest.mark.parametrize(
    "damage",
    [truncate, flip_a_byte, wrong_arrays, lambda p: p.write_bytes(b""), lambda p: p.write_text("not a zip")],
    ids=["truncated", "flipped-byte", "wrong-arrays", "empty", "garbage"],
)
def test_a_damaged_entry_is_recomputed(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, damage: Callable[[Path], None]
) -> None:
    expected = read(root, cached(tmp_path))
    damage(DepthCache(tmp_path).entry_path(LOG_ID, LIDAR_TS))
    counter = Counter(monkeypatch)
    assert_same_depth(read(root, cached(tmp_path)), expected)
    assert counter.projections == 7
    counter.reset()
    read(root, cached(tmp_path))  # the recomputed entry was written back
    assert counter.projections == 0


def shift_intrinsics(root: Path) -> None:
    path = root / "train" / LOG_ID / "calibration" / "intrinsics.feather"
    table = read_feather(path)
    table["cx_px"] = table["cx_px"] + 0.5
    table.to_feather(path)


def shift_extrinsics(root: Path) -> None:
    path = root / "train" / LOG_ID / "calibration" / "egovehicle_SE3_sensor.feather"
    table = read_feather(path)
    table["tz_m"] = table["tz_m"] + 0.01
    table.to_feather(path)


def rewrite_sweep(root: Path) -> None:
    path = root / "train" / LOG_ID / "sensors" / "lidar" / f"{LIDAR_TS}.feather"
    table = read_feather(path)
    table["x"] = table["x"] + np.float32(0.25)  # same size: only the mtime gives it away
    table.to_feather(path)
    stat = path.stat()
    os.utime(path, ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000))


@pytest.mark.parametrize("change", [shift_intrinsics, shift_extrinsics, rewrite_sweep])
def test_a_changed_input_is_a_miss(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, change: Callable[[Path], None]
) -> None:
    root = make_log_copy(tmp_path / "world")
    cache_dir = tmp_path / "cache"
    before = read(root, cached(cache_dir))
    change(root)
    counter = Counter(monkeypatch)
    after = read(root, cached(cache_dir))
    assert counter.projections == 7
    assert_same_depth(after, read(root, LIGHT))
    front_before, front_after = before.cameras[0].depth, after.cameras[0].depth
    assert front_before is not None and front_after is not None
    assert not np.array_equal(front_after.uv_px, front_before.uv_px)


@pytest.mark.parametrize("constant", ["min_depth", "code"])
def test_a_changed_projection_is_a_miss(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch, constant: str
) -> None:
    read(root, cached(tmp_path))
    if constant == "min_depth":
        monkeypatch.setattr(depth, "MIN_DEPTH_M", 2e-3)
    else:
        monkeypatch.setattr(depth_cache, "projection_code_digest", lambda: "edited")
    counter = Counter(monkeypatch)
    read(root, cached(tmp_path))
    assert counter.projections == 7


def _store_repeatedly(cache_dir: Path, key: str, depths: tuple[SparseDepth, ...], times: int) -> None:
    cache = DepthCache(cache_dir)
    for _ in range(times):
        assert cache.store(LOG_ID, LIDAR_TS, key, depths)


def test_concurrent_writers_leave_a_valid_entry(
    root: Path, tmp_path: Path, caplog: pytest.LogCaptureFixture
) -> None:
    sample = read(root, LIGHT)
    depths = tuple(cam.depth for cam in sample.cameras if cam.depth is not None)
    cameras = tuple(
        CameraDepthInputs(c.name, c.intrinsics, c.ego_T_cam, c.timestamp_ns, None) for c in sample.cameras
    )
    key = "k" * 40
    fork = multiprocessing.get_context("fork")  # as DataLoader workers are
    writers = [fork.Process(target=_store_repeatedly, args=(tmp_path, key, depths, 15)) for _ in range(3)]
    for writer in writers:
        writer.start()
    cache = DepthCache(tmp_path)
    loads = 0
    while any(w.is_alive() for w in writers) or loads == 0:
        got = cache.load(LOG_ID, LIDAR_TS, key, cameras)
        if got is not None:
            loads += 1
            for a, b in zip(got, depths, strict=True):
                np.testing.assert_array_equal(a.uv_px, b.uv_px)
    for writer in writers:
        writer.join()
        assert writer.exitcode == 0
    assert "unreadable" not in caplog.text  # the reader never saw a partial entry
    assert [p.name for p in (tmp_path / LOG_ID).iterdir()] == [f"{LIDAR_TS}.npz"]  # no temporary file left


def test_a_failed_write_leaves_nothing_and_the_read_still_works(
    root: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    def disk_full(*args: object, **kwargs: object) -> None:
        raise OSError(28, "No space left on device")

    expected = read(root, LIGHT)
    monkeypatch.setattr(np, "savez", disk_full)
    assert_same_depth(read(root, cached(tmp_path)), expected)
    assert list((tmp_path / LOG_ID).iterdir()) == []
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    monkeypatch.undo()
    assert_same_depth(read(root, cached(not_a_dir)), expected)


def test_benchmark_times_three_passes_and_refuses_a_filled_cache(root: Path, tmp_path: Path) -> None:
    keys = [SampleKey("train", LOG_ID, LIDAR_TS)]
    timing = time_depth_cache(root, "train", keys, LIGHT, tmp_path / "depth")
    assert timing.samples == 1 and timing.entry_mb > 0
    assert timing.warm.cpu_s_per_sample < timing.uncached.cpu_s_per_sample
    with pytest.raises(InvalidArgument, match="already holds entries"):
        time_depth_cache(root, "train", keys, LIGHT, tmp_path / "depth")
